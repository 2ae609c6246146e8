"""PyTorch's conv2d on the shapes mvsflow-bench --convs times, for a
same-machine, same-run comparison, taking turns with mvsflow's own timings.

A small server: the first line it prints is one JSON object (torch
version, threads); then for each JSON shape read on stdin (name, batch,
c_in, c_out, kernel, stride, height, width, calls) it times `calls`
conv2d calls back to back and prints their seconds as one JSON line.
mvsflow-bench sends a shape once per turn, between its own paths' turns on
that shape, so a slow spell of a shared machine falls on both sides alike.
A shape's first request builds its convolution first (untimed).

Run by mvsflow-bench with the thread count of its own runs; needs only
`torch` (pip install torch).
"""

import json
import sys
import time

import torch


def main():
    threads = int(sys.argv[1])
    torch.set_num_threads(threads)
    print(json.dumps({"torch": torch.__version__, "threads": torch.get_num_threads()}), flush=True)
    built = {}
    with torch.no_grad():
        for line in sys.stdin:
            s = json.loads(line)
            if s["name"] not in built:
                built.clear()  # one shape's tensors at a time
                x = torch.rand(s["batch"], s["c_in"], s["height"], s["width"]) * 2 - 1
                conv = torch.nn.Conv2d(
                    s["c_in"], s["c_out"], s["kernel"], stride=s["stride"], padding=s["kernel"] // 2
                )
                built[s["name"]] = (conv, x)
            conv, x = built[s["name"]]
            seconds = []
            for _ in range(s["calls"]):
                t = time.perf_counter()
                conv(x)
                seconds.append(time.perf_counter() - t)
            print(json.dumps({"seconds": seconds}), flush=True)


if __name__ == "__main__":
    main()
