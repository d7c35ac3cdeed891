"""What a test compares to prove that a command left a directory as it was."""
from __future__ import annotations

import hashlib
import os


def snapshot(d) -> dict:
    """{relative path: sha256 of the file, or 'dir'} of everything under d."""
    out = {}
    for dirpath, dirs, files in os.walk(d):
        for name in dirs:
            out[os.path.relpath(os.path.join(dirpath, name), d)] = "dir"
        for name in files:
            p = os.path.join(dirpath, name)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, d)] = hashlib.sha256(fh.read()).hexdigest()
    return out
