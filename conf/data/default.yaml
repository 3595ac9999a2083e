# Demonstrations (paper sec. 4.1-4.2). source: synthetic | folder
source: synthetic
folder: null
setups: [b1c3, b2c1, b2c2, b2c3, b2c4, b3c3, b4c3]
repetitions: 3
seed: 0
rate: 100.0
cutoff_hz: null         # null: the preprocessing's default
n_cycles: 4
heldout_repetitions: [3]   # train on repetitions 1-2, evaluate on 3
feature_scale: physical    # clustering features: physical (angle / 2 pi, torque / 1 N m, grip / 500 N) | zscore
cache_dir: outputs/.cache  # synthesized sets, keyed by the hash of this group
on_error: raise
accept_out_of_range: false   # true: use readings outside the physical ranges (warns)
format: csv                  # how data.folder stores the recordings: csv | rosbag (data=rosbag)
# topics: the rosbag topic map; its default is in conf/data/rosbag.yaml (and the schema)
