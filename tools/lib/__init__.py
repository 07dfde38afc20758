"""What the teledemo commands share (not commands): the supervisor, clock sync, resampling,
episode reports, the rig check and the export's parts."""
