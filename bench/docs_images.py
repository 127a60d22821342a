"""The docs' figures page pictures that are not a benchmark of their own: the shard statistics of generated data
(`sp-shards stats --png-dir`, one PNG per dataset) and small copies of the result plots other benches write into
bench/results (probe curves, per-source losses). Each PNG is shrunk to a palette image of tens of KB into
`--img-dir` (docs/img), so the site stays light and the full-size originals stay the benches' output.

    .venv/bin/python bench/docs_images.py              # ~1 min: generate, convert, stats, shrink
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

from _common import REPO, bench_parser
from prediction_gallery import shrink

BIN = Path(sys.executable).parent
RESULT_PLOTS = {"probe_curves.png": "probe_curves.png", "mixed_losses.png": "mixed_losses.png"}
# dataset -> (sample command arguments, conversion arguments after SRC); the converted sets keep every track
STATS_SETS = {
    "argoverse2": (["argoverse2"], ["argoverse2", "{native}/train"]),
    "waymo": (["waymo"], ["waymo", "{native}/training"]),
    "interaction": (["interaction"], ["interaction", "{native}"]),
}


def sh(*args: str) -> None:
    done = subprocess.run(list(args), capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed ({done.returncode}):\n{done.stderr[-2000:]}")


def stats_images(img_dir: Path, scenarios: int, width: int) -> list[Path]:
    """One statistics PNG per dataset of generated scenarios converted with `--tracks all`."""
    written = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for dataset, (sample, convert) in STATS_SETS.items():
            native = root / "native" / dataset
            sh(str(BIN / "sp-convert"), "sample", *sample, "--out", str(native), "--scenarios", str(scenarios), "-q")
            sh(str(BIN / "sp-convert"), *[a.format(native=native) for a in convert], "--out", str(root / "shards"),
               "--tracks", "all", "-q")
        sh(str(BIN / "sp-shards"), "stats", str(root / "shards"), "--md", str(root / "stats.md"), "--png-dir",
           str(root / "png"), "-q")
        for png in sorted((root / "png").glob("*.png")):
            dest = img_dir / f"stats-{png.stem}.png"
            size = shrink(png, dest, width)
            print(f"{dest.relative_to(REPO)}: {size // 1024} KiB")
            written.append(dest)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = bench_parser(__doc__)
    parser.add_argument("--img-dir", default=str(REPO / "docs" / "img"), help="where the PNGs go")
    parser.add_argument("--scenarios", type=int, default=32, help="generated scenarios per dataset for the stats")
    parser.add_argument("--width", type=int, default=720, help="width of the committed PNGs in pixels")
    args = parser.parse_args(argv)
    img_dir = Path(args.img_dir)
    img_dir.mkdir(parents=True, exist_ok=True)
    for source, name in RESULT_PLOTS.items():
        path = REPO / "bench" / "results" / source
        if path.is_file():
            size = shrink(path, img_dir / name, args.width)
            print(f"{(img_dir / name).relative_to(REPO)}: {size // 1024} KiB")
    stats_images(img_dir, args.scenarios, args.width)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
