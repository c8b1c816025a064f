defaults:
  - base_fit
