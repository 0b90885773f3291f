"""Geometry helpers shared by the stages: surface sampling and point-cloud subsampling."""
