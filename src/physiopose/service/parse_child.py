"""``python -m physiopose.service.parse_child SRC DST MAX_FRAMES``: parse a landmark upload in a process of its own.

The service runs this for large uploads (``parse_in_child_bytes``): ``json.loads`` and pandas hold the interpreter
for up to seconds per call on a large file, which in the worker would stall every stream it serves, and a child
returns all the memory it used when it exits. The result (a ``LandmarkSequence``, or the exception the reader
raised) is pickled to DST, a file in the upload's private temporary directory that only the worker reads back.
"""

from __future__ import annotations

import pickle
import sys


def main(argv: list[str]) -> int:
    src, dst, max_frames = argv[1], argv[2], int(argv[3])
    from physiopose import io

    try:
        out: tuple[str, object] = ("ok", io.read_landmarks(src, max_frames=max_frames))
    except Exception as exc:  # noqa: BLE001 - handed to the worker, which maps it to a 4xx
        out = ("error", exc)
    try:
        payload = pickle.dumps(out, protocol=5)
    except Exception as exc:  # noqa: BLE001 - an exception that does not pickle: keep its text
        payload = pickle.dumps(("error", ValueError(f"{type(exc).__name__}: {exc}")), protocol=5)
    with open(dst, "wb") as fh:
        fh.write(payload)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
