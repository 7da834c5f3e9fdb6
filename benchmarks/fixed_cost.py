"""What a user waits for beyond training: `ascent train ppo CartPole-v1` from the shell, wall time
against the training seconds the run reports, over several runs (median).

    python benchmarks/fixed_cost.py [--runs 5]

Also times `python -c "import torch"` alone, the part no change to ascent can remove.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    ascent = str(Path(sys.executable).parent / "ascent")
    extra, train, imports = [], [], []
    for i in range(args.runs):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import torch"], check=True)
        imports.append(time.perf_counter() - t)
        out = Path(tempfile.mkdtemp()) / "run"
        t = time.perf_counter()
        p = subprocess.run([ascent, "train", "ppo", "CartPole-v1", "--out", str(out), "--quiet"],
                           capture_output=True, text=True, check=True)
        wall = time.perf_counter() - t
        seconds = float(re.search(r"updates in ([0-9.]+) s", p.stdout).group(1))  # type: ignore[union-attr]
        train.append(seconds)
        extra.append(wall - seconds)
        print(f"run {i}: wall {wall:.2f} s, training {seconds:.2f} s, beyond training {wall - seconds:.2f} s",
              flush=True)
    line = (f"`ascent train ppo CartPole-v1`: median {statistics.median(extra):.2f} s beyond a median "
            f"{statistics.median(train):.2f} s of training ({args.runs} runs); `import torch` alone "
            f"{statistics.median(imports):.2f} s. Command: `python benchmarks/fixed_cost.py --runs {args.runs}`")
    print(line)
    (Path(__file__).parent / "results" / "fixed_cost.md").write_text(line + "\n")


if __name__ == "__main__":
    main()
