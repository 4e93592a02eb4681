"""Probe: forward + backward time of the orbit pose's local_correlation against its shift-and-multiply twin, one
thread, on [112, 32, 32, 32] features (7 pairs x 16 objects at the encoder's first resolution) with a (2, 8) reach
and on [112, 32, 16, 16] with the shipped (1, 4) reach; mean of 3 runs after a warm-up.

    python docs/probes/local_correlation_speed.py
"""

from __future__ import annotations

import time

import torch

from polysense.model.orbit_pose import local_correlation, local_correlation_reference


def main() -> None:
    torch.set_num_threads(1)
    for side, radius in ((32, (2, 8)), (16, (1, 4))):
        a = torch.randn(112, 32, side, side, requires_grad=True)
        b = torch.randn(112, 32, side, side, requires_grad=True)
        times = {}
        for f in (local_correlation_reference, local_correlation):
            f(a, b, radius).sum().backward()
            t = time.perf_counter()
            for _ in range(3):
                f(a, b, radius).sum().backward()
            times[f.__name__] = (time.perf_counter() - t) / 3
        ref, fast = times["local_correlation_reference"], times["local_correlation"]
        print(f"{side}x{side}, reach {radius}: twin {ref:.3f} s, fast {fast:.3f} s, x{ref / fast:.1f}")


if __name__ == "__main__":
    main()
