# Read ROS 1 / ROS 2 / MCAP bags (docs/rosbag.md) from a folder, one demonstration per
# subfolder (the bag and its meta.json): data=rosbag data.folder=DIR
# Needs pip install "torchmosaic[ros]". The topic map data.topics (sensor -> topic, message
# type, fields) defaults to torchmosaic.data.rosbag.DEFAULT_TOPICS; change one entry with
# data.topics.ft.topic=/my/ft
defaults:
  - default
source: folder
format: rosbag
folder: ???
