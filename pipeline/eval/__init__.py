"""Evaluation: the benchmark metrics (`metrics`, conventions section 8) and the
benchmark runner behind `pano3d bench` (`benchmark`: methods x scenes, scored and timed)."""
