"""Datasets: the on-disk format, simulated collection, ingest of real recordings
(:func:`ingest_arrays` for clouds captured by your own code)."""

from .arrays import ingest_arrays
from .format import Dataset, Pose, make_split
from .ply import read_ply, write_ply

__all__ = ["Dataset", "Pose", "ingest_arrays", "make_split", "read_ply", "write_ply"]
