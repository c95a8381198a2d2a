"""The pipeline: scan preparation, one anchor's window, pose refinement, the resumable build and its
runners."""
