"""Build the MediaPipe Tasks ``PoseLandmarker`` bundles that physiopose ships (``src/physiopose/data/models/``).

MediaPipe's current releases (1.x, the Tasks API only) ship no pose model; ``PoseLandmarker`` takes a ``.task``
bundle: a zip of the person detector and one landmark network, each a TFLite model carrying the metadata that
says how its input image is normalised. This script makes those bundles from Google's Apache-2.0 BlazePose models
as MediaPipe released them:

* ``pose_detection.tflite`` (the detector) and ``pose_landmark_full.tflite``: the ``mediapipe==0.10.21`` wheel
  (``mediapipe/modules/...``), the last release that shipped them;
* ``pose_landmark_lite.tflite`` and ``pose_landmark_heavy.tflite``: the npm package ``@mediapipe/pose``
  0.5.1675469404 (pinned by ``device-page-npm/package-lock.json``; its ``pose_landmark_full.tflite`` is
  byte-identical to the wheel's, so the three landmark networks are one release).

Every input is checked against its SHA-256 below before it is used, and the output is byte-for-byte reproducible
(entries in a fixed order, stored uncompressed, fixed time stamps), so ``--check`` can confirm that the shipped
bundles are what this script makes. Their hashes are recorded in ``src/physiopose/data/models/SHA256SUMS``, which
``physiopose.capture`` checks when it opens a bundle and the tests check against the files.

lite and full go into ``src/physiopose/data/models`` (physiopose's wheel), heavy into the package
``packages/physiopose-model-heavy`` (``physiopose[heavy]``): with it physiopose's wheel would be 86 MB.

Run it with **mediapipe 0.10.21** installed (Python 3.11 or 3.12, NumPy < 2, e.g. a throw-away venv): its metadata
writer is used, and mediapipe 1.x's cannot run (its compiled ``_pywrap_metadata_version`` is not in the wheel).
It also needs ``npm ci --prefix device-page-npm`` (lite and heavy come from there)::

    python scripts/build_task_bundles.py                  # downloads the 0.10.21 wheel with pip (no deps, 36 MB)
    python scripts/build_task_bundles.py --wheel mediapipe-0.10.21-cp311-cp311-manylinux_2_28_x86_64.whl
    python scripts/build_task_bundles.py --check          # rebuild in a temporary folder and compare
"""

from __future__ import annotations

import argparse
import hashlib
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "src" / "physiopose" / "data" / "models"
HEAVY_OUT = ROOT / "packages" / "physiopose-model-heavy" / "src" / "physiopose_model_heavy"
"""heavy goes into a package of its own (physiopose[heavy]): in physiopose's wheel it would make it 86 MB."""
NODE_POSE = ROOT / "device-page-npm" / "node_modules" / "@mediapipe" / "pose"
SUMS = "SHA256SUMS"

WHEEL_REQUIREMENT = "mediapipe==0.10.21"
INPUTS = {
    # name: where it comes from (the wheel's path, or the npm package's file)
    "pose_detection.tflite": "wheel:mediapipe/modules/pose_detection/pose_detection.tflite",
    "pose_landmark_full.tflite": "wheel:mediapipe/modules/pose_landmark/pose_landmark_full.tflite",
    "pose_landmark_lite.tflite": "npm:pose_landmark_lite.tflite",
    "pose_landmark_heavy.tflite": "npm:pose_landmark_heavy.tflite",
}
SHA256 = {
    "pose_detection.tflite": "9ba9dd3d42efaaba86b4ff0122b06f29c4122e756b329d89dca1e297fd8f866c",
    "pose_landmark_full.tflite": "e9a5c5cb17f736fafd4c2ec1da3b3d331d6edbe8a0d32395855aeb2cdfd64b9f",
    "pose_landmark_lite.tflite": "f17bfbecadb61c3be1baa8b8d851cc6619c870a87167b32848ad20db306b9d61",
    "pose_landmark_heavy.tflite": "59e42d71bcd44cbdbabc419f0ff76686595fd265419566bd4009ef703ea8e1fe",
}
"""SHA-256 of each input model as released (checked before use)."""

# (file name inside the bundle, input model, image normalisation mean and std, number of outputs): the detector
# takes pixels scaled to [-1, 1], the landmark networks to [0, 1], as MediaPipe's own graphs feed them
# (pose_detection_cpu.pbtxt, pose_landmark_by_roi_cpu.pbtxt); PoseLandmarker looks the two up by these names.
DETECTOR = ("pose_detector.tflite", "pose_detection.tflite", 127.5, 127.5, 2)
VARIANTS = ("lite", "full", "heavy")
IN_WHEEL = ("lite", "full")
"""The bundles written to ``src/physiopose/data/models`` (and so into physiopose's wheel); heavy to
:data:`HEAVY_OUT`. ``SHA256SUMS`` records all three."""
_FIXED_TIME = (1980, 1, 1, 0, 0, 0)


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _download_wheel(folder: Path) -> Path:
    """``pip download mediapipe==0.10.21`` (the wheel only, no dependencies) into ``folder``."""
    cmd = [sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:"]
    cmd += ["--python-version", "3.11", "--platform", "manylinux_2_28_x86_64", WHEEL_REQUIREMENT, "-d", str(folder)]
    subprocess.run(cmd, check=True)
    found = sorted(folder.glob("mediapipe-0.10.21-*.whl"))
    if not found:
        raise SystemExit(f"pip download did not produce a mediapipe 0.10.21 wheel in {folder}")
    return found[0]


def read_inputs(wheel: Path, node_pose: Path) -> dict[str, bytes]:
    """The four released models, each checked against :data:`SHA256` (SystemExit naming the one that differs)."""
    out: dict[str, bytes] = {}
    with zipfile.ZipFile(wheel) as z:
        for name, where in INPUTS.items():
            kind, path = where.split(":", 1)
            if kind == "wheel":
                out[name] = z.read(path)
            else:
                f = node_pose / path
                if not f.is_file():
                    raise SystemExit(f"{f} is missing: run `npm ci --prefix device-page-npm` first")
                out[name] = f.read_bytes()
    for name, data in out.items():
        if sha256(data) != SHA256[name]:
            raise SystemExit(f"{name}: SHA-256 {sha256(data)} is not the released model's {SHA256[name]}")
    return out


def _with_metadata(model: bytes, name: str, mean: float, std: float, n_outputs: int) -> bytes:
    from mediapipe.tasks.python.metadata.metadata_writers import metadata_writer as mw

    writer = mw.MetadataWriter.create(bytearray(model)).add_general_info(name)
    writer.add_image_input([mean], [std])
    for k in range(n_outputs):
        writer.add_feature_output(name=f"output_{k}")
    populated, _ = writer.populate()
    return bytes(populated)


def bundle_bytes(models: dict[str, bytes], variant: str) -> bytes:
    """One ``pose_landmarker_<variant>.task``: detector + landmark network, reproducible zip."""
    import io

    det_name, det_src, det_mean, det_std, det_n = DETECTOR
    entries = [
        (det_name, _with_metadata(models[det_src], det_name, det_mean, det_std, det_n)),
        (
            "pose_landmarks_detector.tflite",
            _with_metadata(models[f"pose_landmark_{variant}.tflite"], "pose_landmarks_detector.tflite", 0.0, 255.0, 5),
        ),
    ]
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as z:
        for name, data in entries:
            info = zipfile.ZipInfo(name, date_time=_FIXED_TIME)
            info.external_attr = 0o644 << 16
            z.writestr(info, data)
    return buf.getvalue()


def build(out: Path, heavy_out: Path, wheel: Path, node_pose: Path) -> dict[str, Path]:
    """Write lite and full and ``SHA256SUMS`` into ``out``, heavy into ``heavy_out``; returns {file name: path}."""
    models = read_inputs(wheel, node_pose)
    sums: dict[str, str] = {}
    written: dict[str, Path] = {}
    for variant in VARIANTS:
        name = f"pose_landmarker_{variant}.task"
        folder = out if variant in IN_WHEEL else heavy_out
        folder.mkdir(parents=True, exist_ok=True)
        data = bundle_bytes(models, variant)
        (folder / name).write_bytes(data)
        sums[name] = sha256(data)
        written[name] = folder / name
    (out / SUMS).write_text("".join(f"{h}  {n}\n" for n, h in sorted(sums.items())), encoding="utf-8")
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--wheel", type=Path, help="a mediapipe 0.10.21 wheel (default: pip download it)")
    ap.add_argument("--node-pose", type=Path, default=NODE_POSE, help="the @mediapipe/pose npm package folder")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--heavy-out", type=Path, default=HEAVY_OUT)
    ap.add_argument("--check", action="store_true", help="rebuild in a temporary folder and compare with --out")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="physiopose-bundles-") as tmp:
        wheel = args.wheel or _download_wheel(Path(tmp) / "wheel")
        target = Path(tmp) / "out" if args.check else args.out
        written = build(target, target if args.check else args.heavy_out, wheel, args.node_pose)
        for name, path in sorted(written.items()):
            print(f"{sha256(path.read_bytes())}  {name}  {path.stat().st_size} bytes")
        if args.check:
            shipped = (args.out / SUMS).read_text(encoding="utf-8") if (args.out / SUMS).is_file() else ""
            rebuilt = (target / SUMS).read_text(encoding="utf-8")
            if shipped != rebuilt:
                print(f"differs from {args.out / SUMS}:\n{shipped}", file=sys.stderr)
                return 1
            for name, path in written.items():
                have = (args.out if name != "pose_landmarker_heavy.task" else args.heavy_out) / name
                if have.read_bytes() != path.read_bytes():
                    print(f"{have} differs from the rebuilt bundle", file=sys.stderr)
                    return 1
            print(f"the bundles in {args.out} and {args.heavy_out} are what this script builds")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
