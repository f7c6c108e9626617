"""Synthetic UAV sample surveys: ODM-like orthophoto/DSM/DTM, public records and the truth."""

from pipeline.sample.generator import SamplePaths, generate_sample

__all__ = ["SamplePaths", "generate_sample"]
