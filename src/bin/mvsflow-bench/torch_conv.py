"""PyTorch's conv2d on the shapes mvsflow-bench --convs times, for a
same-machine, same-run comparison. Reads one JSON list of shapes on stdin
(name, batch, c_in, c_out, kernel, stride, height, width), prints one JSON
object: torch version, threads, and per shape the minimum and median seconds.

Run by mvsflow-bench with the thread count of its own runs; needs only
`torch` (pip install torch).
"""

import json
import statistics
import sys
import time

import torch


def main():
    threads, repeats = int(sys.argv[1]), int(sys.argv[2])
    torch.set_num_threads(threads)
    shapes = json.load(sys.stdin)
    out = {"torch": torch.__version__, "threads": torch.get_num_threads(), "seconds": {}}
    with torch.no_grad():
        for s in shapes:
            x = torch.rand(s["batch"], s["c_in"], s["height"], s["width"]) * 2 - 1
            conv = torch.nn.Conv2d(
                s["c_in"], s["c_out"], s["kernel"], stride=s["stride"], padding=s["kernel"] // 2
            )
            conv(x)  # warm-up
            times = []
            for _ in range(repeats):
                t = time.perf_counter()
                conv(x)
                times.append(time.perf_counter() - t)
            # The minimum, as mvsflow-bench reports its own (the median beside it).
            out["seconds"][s["name"]] = min(times)
            out.setdefault("median_seconds", {})[s["name"]] = statistics.median(times)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
