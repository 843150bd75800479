"""hybrid-datagen: hybrid fisheye/perspective training data (imports hybridpoint, never the reverse)."""
