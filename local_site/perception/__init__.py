"""Local-site perception: objects in the RGB-D stream (detector, tracker) and the overhead
camera's calibration from floor markers."""
