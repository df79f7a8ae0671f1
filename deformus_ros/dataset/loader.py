"""A PyTorch-style map dataset over a `deformus dataset` directory: item i is (image, pose, force).

Duck-typed (`__len__`, `__getitem__`), so `torch.utils.data.DataLoader(UltrasoundFrames(root))` works
without this module importing torch. Images are read straight from the MCAP files at the byte offset the
frame index records — no MCAP scan, no ROS — through one read-only memory map per file.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from .store import INDEX, DatasetError

POSE_COLUMNS = ("x_m", "y_m", "z_m", "qw", "qx", "qy", "qz")
FORCE_COLUMNS = ("force_x_n", "force_y_n", "force_z_n")


class UltrasoundFrames:
    """Frames of a dataset directory, in index order (trajectory, then frame).

    image: (rows, columns) uint8 B-mode, row 0 at the probe face; pose: (7,) float64 probe-face centre (m)
    and unit quaternion (w, x, y, z) in the phantom frame; force: (3,) float64 N, the probe's force on the
    tissue in the phantom frame (zeros out of contact). `transform(image, pose, force)`, when given, maps
    each item (e.g. to tensors). `trajectories` keeps only those trajectories (e.g. a train/test split).
    """

    def __init__(self, root: str | Path, transform: Callable | None = None,
                 trajectories: list[str] | None = None):
        import pyarrow as pa
        import pyarrow.compute as pc
        import pyarrow.parquet as pq
        self.root = Path(root)
        index = self.root / INDEX
        if not index.is_file():
            raise DatasetError(f"{self.root}: no {INDEX} (not a deformus dataset, or its run has not finished)")
        table = pq.read_table(index)
        if trajectories is not None:
            unknown = sorted(set(trajectories) - set(table.column("trajectory").to_pylist()))
            if unknown:
                raise DatasetError(f"trajectories: {unknown[0]!r} is not in {index}")
            table = table.filter(pc.is_in(table.column("trajectory"), value_set=pa.array(trajectories)))
        self.table = table
        self.transform = transform
        self._files = table.column("file").to_pylist()
        self._offsets = table.column("pixels_offset").to_numpy()
        self._shape = np.stack([table.column(c).to_numpy() for c in ("image_rows", "image_columns", "image_step")],
                               axis=1)
        self._poses = np.stack([table.column(c).to_numpy() for c in POSE_COLUMNS], axis=1)
        self._forces = np.stack([table.column(c).to_numpy() for c in FORCE_COLUMNS], axis=1)
        self._maps: dict[str, np.memmap] = {}

    def __len__(self) -> int:
        return self.table.num_rows

    def __getitem__(self, i: int):
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"index: got {type(i).__name__}, expected an integer")
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"index {i} out of range for {n} frames")
        i = int(i) % n
        rows, columns, step = (int(v) for v in self._shape[i])
        pixels = self._map(self._files[i])[self._offsets[i]: self._offsets[i] + rows * step]
        image = np.array(pixels.reshape(rows, step)[:, :columns])  # a copy: the map stays read-only
        sample = (image, self._poses[i].copy(), self._forces[i].copy())
        return self.transform(*sample) if self.transform is not None else sample

    def row(self, i: int) -> dict:
        """Everything the index holds about frame i (trajectory, stamp, indentation, file, offsets...)."""
        return {name: self.table.column(name)[i].as_py() for name in self.table.column_names}

    def _map(self, file: str) -> np.memmap:
        if file not in self._maps:
            self._maps[file] = np.memmap(self.root / file, dtype=np.uint8, mode="r")
        return self._maps[file]
