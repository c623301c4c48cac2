"""Peak RSS of reading a bz2 bomb, the attack's shape: a `1 1 1` header and its 16 values,
then MIB mebibytes of "0 " lines (not a test).

Usage: python bench/bal_bomb_rss.py [MIB] [--root TREE]
Each run is a fresh subprocess (so ru_maxrss is its own): it imports the solver from TREE
(default: this checkout), records its RSS, reads the bomb with read_bal under the 2 GiB
default cap, and prints the peak RSS above that baseline, the error and the time taken.
"""

from __future__ import annotations

import argparse
import bz2
import json
import subprocess
import sys
import tempfile
from pathlib import Path

HEAD = b"1 1 1\n0 0 1.5 2.5\n" + b"0.1\n" * 12
CHILD = r"""
import json, resource, sys, time
from solver.bal import BALFormatError, read_bal
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
start = time.process_time()
try:
    read_bal(sys.argv[1], max_decompressed_bytes=2048 << 20)
    error = None
except BALFormatError as exc:
    error = str(exc)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"base_mib": base / 1024, "peak_mib": peak / 1024,
                  "grown_mib": (peak - base) / 1024, "cpu_s": time.process_time() - start,
                  "error": error}))
"""


def bomb(mib: int) -> bytes:
    """bz2 streams, concatenated: HEAD then `mib` MiB of b"0 \\n" lines (cheap to build)."""
    block = bz2.compress(b"0 \n" * ((1 << 20) // 3))
    return bz2.compress(HEAD) + block * mib


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mib", nargs="?", type=int, default=300)
    parser.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1])
    args = parser.parse_args()
    with tempfile.NamedTemporaryFile(suffix=".bz2") as f:
        data = bomb(args.mib)
        f.write(data)
        f.flush()
        out = subprocess.run([sys.executable, "-c", CHILD, f.name], cwd=args.root,
                             capture_output=True, text=True, check=True).stdout
    result = json.loads(out)
    print(f"{args.root}: {len(data)} bytes of bz2, {args.mib} MiB of text: peak RSS "
          f"{result['peak_mib']:.0f} MiB ({result['grown_mib']:+.0f} MiB over the "
          f"{result['base_mib']:.0f} MiB after imports), {result['cpu_s']:.2f} s CPU; "
          f"{result['error']}")


if __name__ == "__main__":
    main()
