"""Factory calibration: the calibration file (`file`), image measurements (`measure`), one module per
stage (`mount_stage`, `fov`, `zoom`, `backlash`, `check`, sharing `stage`) and the run (`run`)."""
