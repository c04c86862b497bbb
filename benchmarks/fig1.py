"""Fig. 1's cost (the PNG of ``tiltsil envelope grid``): matplotlib's import, then draw + save of
the figure, apart from the grid's compute. Prints the machine line first (benchmarks/_machine.py).

    python benchmarks/fig1.py [CONFIG ...]   # default: paper_pil inhouse_hw
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _machine import machine_line  # noqa: E402


def main(names) -> None:
    print(machine_line())
    from tiltsil.allocator.report import run_grid
    from tiltsil.config import load_vehicle

    t = time.perf_counter()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401

    print(f"import matplotlib(.pyplot): {time.perf_counter() - t:.2f} s")
    from tiltsil.allocator import plots

    with tempfile.TemporaryDirectory() as d:
        for name in names:
            t0 = time.perf_counter()
            _res, _files, s = run_grid(load_vehicle(name), out=None, figures=False)
            t1 = time.perf_counter()
            best = min(_draw(plots, s, Path(d) / f"{name}_{k}.png") for k in range(3))
            print(f"{name}: grid compute {t1 - t0:.2f} s; Fig. 1 draw + save, best of 3: {best:.3f} s")


def _draw(plots, s, path) -> float:
    from tiltsil.allocator.report import _figure

    t = time.perf_counter()
    _figure("fig_envelope", path, s, "bench")  # as envelope grid draws and saves it
    return time.perf_counter() - t


if __name__ == "__main__":
    main(sys.argv[1:] or ["paper_pil", "inhouse_hw"])
