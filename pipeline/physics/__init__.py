"""Physical plausibility of a placed scene (issue 7): contact physics (`contact`)."""
