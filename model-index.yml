Import:
  - configs/bevdepth/metafile.yml
  - configs/iabev/metafile.yml
