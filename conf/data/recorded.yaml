# Read recordings (the format in docs/recording-format.md) from a folder:
# data=recorded data.folder=DIR
defaults:
  - default
source: folder
folder: ???
