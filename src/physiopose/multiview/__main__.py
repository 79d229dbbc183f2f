"""``python -m physiopose.multiview RECORDING_DIR OUT.npz``: build, summarise and save a reference."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from physiopose.evaluation.accuracy import mpjpe
from physiopose.multiview.reference import build_reference


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m physiopose.multiview RECORDING_DIR OUT.npz [--landmarks DIR]``: build, summarise, save."""
    import argparse
    import json

    ap = argparse.ArgumentParser(
        prog="python -m physiopose.multiview",
        description="Build a multi-view BlazePose reference (see build_reference).",
    )
    ap.add_argument("recording_dir", type=Path)
    ap.add_argument("out", type=Path, help="output .npz (e.g. data/reference/<recording>/reference.npz)")
    ap.add_argument(
        "--landmarks", type=Path, default=None, help="directory of <cam>.npz landmark files (default: run BlazePose)"
    )
    args = ap.parse_args(argv)
    ref = build_reference(args.recording_dir, args.landmarks)
    out = args.out
    ref.save(out)
    stats = ref.stats()
    for n in ref.names:
        w = ref.landmarks[n].world[: len(ref.time_s)]
        stats.setdefault("blazepose_world_mpjpe_mm", {})[n] = {
            "3d": mpjpe(w, ref.loo[n]) * 1000,
            "xy": mpjpe(w, ref.loo[n], plane="xy") * 1000,
        }
    print(json.dumps(stats, indent=1, default=lambda x: round(float(x), 4)))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
