#!/usr/bin/env python
"""Run BlazePose on the development videos and store compact landmark files in the repository.

Writes ``data/landmarks/<recording>/<cam>.npz`` (keys: normalized, world, visibility, presence, time_s, fps,
width, height, model, source) for every video of ``pose2sim-single`` (cam01..cam04) and ``sports2d-demo``.
The source videos are BSD-3-Clause (David Pagnon: Pose2Sim 0.10.49, Sports2D 0.8.34).

Usage::

    python scripts/extract_dev_landmarks.py [--data /work/shared/data] [--out data/landmarks] [--force]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from physiopose.capture import extract_landmarks
from physiopose.io import LandmarkSequence

RECORDINGS: tuple[str, ...] = ("pose2sim-single", "sports2d-demo")
REPO = Path(__file__).resolve().parents[1]


def extract_recording(recording_dir: Path, out_dir: Path, force: bool = False) -> list[tuple[str, LandmarkSequence]]:
    """Extract every ``*.mp4`` of ``recording_dir`` into ``out_dir/<stem>.npz``; returns (name, result) pairs."""
    videos = sorted(recording_dir.glob("*.mp4"))
    if not videos:
        raise ValueError(f"no .mp4 video in {recording_dir}")
    done: list[tuple[str, LandmarkSequence]] = []
    for video in videos:
        target = out_dir / f"{video.stem}.npz"
        if target.exists() and not force:
            print(f"{target} exists, skipping (use --force)")
            continue
        res = extract_landmarks(video, progress=False)
        res.source = f"{recording_dir.name}/{video.name}"
        res.save_npz(target)
        done.append((video.stem, res))
        rate = res.n_frames / res.elapsed_s
        print(
            f"{recording_dir.name}/{video.name}: {res.n_frames} frames {res.width}x{res.height} @ {res.fps:g} fps, "
            f"detected {int(res.detected.sum())}, {rate:.1f} frames/s -> {target.relative_to(REPO)}"
        )
    return done


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("/work/shared/data"))
    ap.add_argument("--out", type=Path, default=REPO / "data" / "landmarks")
    ap.add_argument("--force", action="store_true", help="re-extract existing files")
    args = ap.parse_args(argv)
    total_frames, total_s = 0, 0.0
    for rec in RECORDINGS:
        rec_dir = args.data / rec
        if not rec_dir.is_dir():
            print(f"missing recording directory {rec_dir}", file=sys.stderr)
            return 1
        for _, res in extract_recording(rec_dir, args.out / rec, force=args.force):
            total_frames += res.n_frames
            total_s += res.elapsed_s
    if total_frames:
        print(
            f"total: {total_frames} frames in {total_s:.1f} s = {total_frames / total_s:.1f} frames/s "
            "(decode + BlazePose)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
