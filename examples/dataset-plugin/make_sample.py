"""Writes the committed sample (`sample/train/`: 2 drives, 3 scenarios) with the plug-in's own sample writer:

    cd examples/dataset-plugin && python make_sample.py

The same files come out of `sp-convert sample tracklog --out sample --scenarios 3 --seed 0` once the plug-in is
installed; the simulator is seeded, so a rerun writes the same bytes.
"""

from __future__ import annotations

from pathlib import Path

from sp_tracklog.write import write_sample_set

if __name__ == "__main__":
    print(write_sample_set(Path(__file__).resolve().parent / "sample", 3, 0, "train", False))
