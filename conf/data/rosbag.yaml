# Read ROS 1 / ROS 2 / MCAP bags (docs/rosbag.md) from a folder, one demonstration per
# subfolder (the bag and its meta.json): data=rosbag data.folder=DIR
# Needs pip install "torchmosaic[ros]". Change one entry: data.topics.ft.topic=/my/ft
defaults:
  - default
source: folder
format: rosbag
folder: ???
topics:                      # sensor -> topic, message type, fields (column: dotted path)
  ft:
    topic: /ft_sensor/wrench
    type: geometry_msgs/msg/WrenchStamped
    fields: {torque_z: wrench.torque.z, force_z: wrench.force.z}
  mocap:                     # the cap's pose; rotation: a quaternion -> r00..r22
    topic: /mocap/cap/pose
    type: geometry_msgs/msg/PoseStamped
    fields: {rotation: pose.orientation}
  hand:                      # the hand's pose, joined with the cap's on equal stamps
    topic: /mocap/hand/pose
    type: geometry_msgs/msg/PoseStamped
    fields: {hand_x: pose.position.x, hand_y: pose.position.y, hand_z: pose.position.z}
  tactile:                   # pressures: one value per patch, in the order of columns
    topic: /tactile/pressure
    type: std_msgs/msg/Float64MultiArray
    fields: {pressures: data}
    columns: null            # null: the 36 Tekscan Grip patches (recording.TACTILE_COLUMNS)
