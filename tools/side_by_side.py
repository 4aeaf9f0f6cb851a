"""Issue 6's speed comparison, alternated on one machine: `cargo bench --bench policy` against the
PyTorch peer (`tools/peer_perceiver.py`), pair by pair, so that both see the same load.

    python3 tools/side_by_side.py --python /tmp/tv/bin/python --threads 1 --pairs 6

Each pair runs criterion's `train_step/cpu_default_batch4_threads{T}` (forward + backward + LAMB,
batch 4) and then the peer (forward + backward + AdamW, the same network) with T threads, and
prints both medians: criterion's median sample (target/criterion/.../new/estimates.json) and the
peer's median step. The last line counts the pairs where nbagent took less time. Nothing here is
part of the build or the tests; the peer needs torch (`pip install torch==2.15.0` in a venv).
"""

import argparse
import json
import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def ours(threads):
    name = f"cpu_default_batch4_threads{threads}"
    subprocess.run(
        ["cargo", "bench", "--bench", "policy", "--", name],
        cwd=ROOT,
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    path = os.path.join(ROOT, "target", "criterion", "train_step", name, "new", "estimates.json")
    with open(path) as f:
        return json.load(f)["median"]["point_estimate"] / 1e6


def peer(python, threads):
    out = subprocess.run(
        [python, os.path.join(ROOT, "tools", "peer_perceiver.py"), "--threads", str(threads)],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    m = re.search(r"median ([0-9.]+) ms", out)
    if not m:
        sys.exit(f"the peer printed no median:\n{out}")
    return float(m.group(1))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--python", required=True, help="a Python with torch 2.15 (the peer's)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--pairs", type=int, default=6)
    args = ap.parse_args()
    wins = 0
    print(f"threads {args.threads}: pair, nbagent median (ms), PyTorch median (ms), nbagent / PyTorch")
    for i in range(args.pairs):
        a = ours(args.threads)
        b = peer(args.python, args.threads)
        wins += a < b
        print(f"{i + 1}  {a:.1f}  {b:.1f}  {a / b:.3f}", flush=True)
    print(f"nbagent took less time in {wins} of {args.pairs} pairs")


if __name__ == "__main__":
    main()
