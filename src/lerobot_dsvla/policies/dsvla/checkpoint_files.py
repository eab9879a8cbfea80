"""Checks of a checkpoint's files that name the broken file, before anything expensive is built."""

import json
import struct
from pathlib import Path


class CheckpointError(Exception):
    """A local checkpoint folder is missing a file or holds a broken one; the message names it."""


def check_safetensors(path: str | Path) -> None:
    """Check that a ``.safetensors`` file is complete: its header parses and covers the file.

    Reads only the header, so it costs the same for any file size.

    Args:
        path: The file.

    Raises:
        CheckpointError: If the file is shorter than its header says (an interrupted copy or
            download) or its header is not a safetensors header.
    """
    path = Path(path)
    size = path.stat().st_size
    advice = "copy or download the checkpoint again (or re-save it)"
    with path.open("rb") as f:
        prefix = f.read(8)
        if len(prefix) < 8:
            raise CheckpointError(f"{path} is truncated ({size} bytes, not even a header); {advice}.")
        (header_len,) = struct.unpack("<Q", prefix)
        if 8 + header_len > size:
            raise CheckpointError(
                f"{path} is truncated: its header alone needs {8 + header_len} bytes, the file has {size}; "
                f"{advice}."
            )
        try:
            header = json.loads(f.read(header_len))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise CheckpointError(
                f"{path} is not a safetensors file (unreadable header); {advice}."
            ) from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{path} is not a safetensors file (unreadable header); {advice}.")
    ends = [
        int(t["data_offsets"][1]) for k, t in header.items() if k != "__metadata__" and isinstance(t, dict)
    ]
    expected = 8 + header_len + max(ends, default=0)
    if size < expected:
        raise CheckpointError(
            f"{path} is truncated: {size} bytes, its header describes {expected}; {advice}."
        )
