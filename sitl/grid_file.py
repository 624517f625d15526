"""A map's acceleration grid (``sitl.geometry.MapGrid``) saved once per swarm and loaded by each
process, so N vehicles do not each rebuild it from the map's polygons at start-up.

The file holds the grid's fields verbatim plus the map file it came from and that file's size
and modification time; ``load_grid`` refuses a file that does not match the map it is given."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from maps.files import atomic_path
from maps.mapdata import MapData
from sitl.geometry import MapGrid, build_grid


def _stamp(map_data: MapData) -> str:
    p = map_data.path
    if p is None:
        return f"{map_data.name}:memory"
    st = os.stat(p)
    return f"{Path(p).resolve()}:{st.st_size}:{st.st_mtime_ns}"


def save_grid(path, map_data: MapData, grid: MapGrid | None = None) -> MapGrid:
    grid = grid if grid is not None else build_grid(map_data)
    with atomic_path(path, suffix=".npz") as tmp:  # np.savez appends .npz to other names
        np.savez(
            tmp, stamp=np.array(_stamp(map_data)), **{k: np.asarray(v) for k, v in grid._asdict().items()}
        )
    return grid


def load_grid(path, map_data: MapData) -> MapGrid:
    """The grid saved for ``map_data``; builds it afresh if the file is for another map version."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["stamp"]) != _stamp(map_data):
                return build_grid(map_data)
            fields = {}
            for name in MapGrid._fields:
                v = z[name]
                kind = str(MapGrid.__annotations__.get(name, ""))
                if v.ndim == 0:
                    fields[name] = int(v) if "int" in kind else float(v)
                else:
                    fields[name] = np.ascontiguousarray(v)
    except (OSError, KeyError, ValueError):
        return build_grid(map_data)
    return MapGrid(**fields)
