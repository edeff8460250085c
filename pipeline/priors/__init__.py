"""Priors that stand in for measurements (issue 7): the floor prior (`floor`)."""
