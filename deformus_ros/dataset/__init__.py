"""Datasets at scale: many trajectories simulated on Ray (`engine`), stored as one MCAP per trajectory with
a Parquet frame index (`store`), read back by a PyTorch-style dataset (`loader`).

Only `engine` imports Ray, and only when it runs; `store` and `loader` need pyarrow and numpy, not ROS.
"""
from .store import DatasetError

__all__ = ["DatasetError"]
