# The paper's bottle-cap task (default; task.name=bottle is the schema's default): the data,
# bottle and robot groups apply.
