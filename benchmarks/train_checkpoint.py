"""Recipe of the shipped checkpoint ``checkpoints/syncmatch_synth_v1.pt`` (README "Training").

1. Renders the training suite: 2 sequences of each synthetic family except long_loop, 120 frames of
   320x240 each, seeds derived from 50000 (disjoint from every test and benchmark, which use seeds below
   50000 for training data and the features benchmark's 70000+).
2. Runs ``syncpose train`` on it (self-supervised: no pose is read for the loss; ground truth of the
   held-aside tail of each sequence scores the evaluation only).
3. Stores the result as float16 weights in ``checkpoints/syncmatch_synth_v1.pt``.

    python benchmarks/train_checkpoint.py [--steps 600] [--out runs/train_synth_v1] [--threads 2]

Resumable: run it again after a kill and it continues from the last checkpoint.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

FAMILIES = ("easy", "fast_motion", "low_texture", "repetitive_texture", "lighting_change", "depth_holes",
            "misregistered_depth")
SEED = 50000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=REPO / "data" / "train_synth")
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "train_synth_v1")
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--ship", type=Path, default=REPO / "checkpoints" / "syncmatch_synth_v1.pt")
    args = parser.parse_args()

    from stages.synth import write_suite
    from stages.train import export_half

    start = time.perf_counter()
    write_suite(args.data, seed=SEED, per_family=2, num_frames=120, width=320, height=240, families=FAMILIES)
    print(f"rendered {len(FAMILIES) * 2} sequences in {time.perf_counter() - start:.0f} s", flush=True)
    command = [sys.executable, "-m", "pipeline.train_cli", "train", "--data", str(args.data), "--out", str(args.out),
               "--dataset", "folder", "--steps", str(args.steps), "--resolution", "120x160", "--views", "5",
               "--batch", "2", "--spacing", "2-10", "--checkpoint-every", "50", "--eval-every", "100",
               "--eval-clips", "8", "--seed", str(SEED), "--threads", str(args.threads), "--device", "auto"]
    print("$ syncpose " + " ".join(command[3:]), flush=True)
    start = time.perf_counter()
    subprocess.run(command, check=True, cwd=REPO)
    print(f"trained in {time.perf_counter() - start:.0f} s", flush=True)
    export_half(args.out / "checkpoint.pt", args.ship, extra={"recipe": "benchmarks/train_checkpoint.py",
                                                              "data": f"synth suite seed {SEED}, 14 x 120 frames"})
    print(f"shipped {args.ship} ({args.ship.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
