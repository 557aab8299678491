"""PFM reading for the bench scripts' Python side (a benchmark helper, never a dependency)."""
import numpy as np


def read_pfm(path):
    """A single-channel PFM as a float32 array, top row first."""
    with open(path, "rb") as f:
        assert f.readline().strip() == b"Pf", f"{path}: not a single-channel PFM"
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        a = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4").reshape(h, w)
    return np.flipud(a).astype(np.float32)
