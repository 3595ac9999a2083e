# Read recordings (the format in README.md) from a folder: data=recorded data.folder=DIR
defaults:
  - default
source: folder
folder: ???
