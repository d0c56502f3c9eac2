"""``python -m coffee.bench descriptor``: the sparse ResNet descriptor next to a dense conv stack.

For N keypoints sampled along random smooth curves (like shadow boundaries) on an H x W grid, it times the
SparseResNetDescriptor per frame (quantisation, kernel maps and network: everything a new frame costs) and
the same architecture built from dense ``nn.Conv2d`` layers over the full image, and prints both with the
speed ratio, in one run.

Peak memory: each configuration runs in a fresh child process, and its first forward's peak is
:class:`coffee.eval.timing.PeakMemory` (the sampled resident set above the level before it on CPU, so it
includes allocator slack; the CUDA allocator's peak on a GPU).

The descriptor is the shipped model's (its architecture and weights); ``--architecture paper`` times the
paper's 256-d one with random weights. The dense stack has the same widths.

Options: ``--sizes 512 2048 8192 --image 512 --repeats 5 --threads 1 --device cpu --train --no-dense``.
One thread by default, for both sides: on a shared machine OpenMP threads stall in their barriers whenever
another process holds a core.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import platform
import subprocess
import sys
import time

import torch
import torch.nn.functional as F
from torch import nn

from coffee.eval.timing import PeakMemory
from coffee.feature.descriptor import SparseResNetDescriptor
from coffee.pipeline import Coffee

__all__ = ["DenseResNetStack", "main", "random_curve_keypoints"]


def random_curve_keypoints(
    num: int, height: int, width: int, generator: torch.Generator | None = None, step: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """``num`` keypoints along random smooth curves, and a shadow size for each.

    Each curve starts at a random point and walks ``step`` px at a time with a slowly drifting heading,
    for 40 to 400 steps or until it leaves the image; curves are drawn until ``num`` points exist.

    Returns:
        ``(xy (num, 2) float32, sizes (num,) float32 in px)``.
    """
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    pts: list[torch.Tensor] = []
    total = 0
    while total < num:
        length = int(torch.randint(40, 400, (1,), generator=g))
        start = torch.rand(2, generator=g) * torch.tensor([width - 1.0, height - 1.0])
        heading = float(torch.rand(1, generator=g)) * 2 * math.pi
        turn = torch.cumsum(torch.randn(length, generator=g) * 0.08, 0) + heading
        path = start + torch.cumsum(torch.stack([turn.cos(), turn.sin()], 1) * step, 0)
        inside = ((path >= 0) & (path <= torch.tensor([width - 1.0, height - 1.0]))).all(1)
        stop = int(inside.long().argmin()) if not bool(inside.all()) else length
        if stop == 0:
            continue
        pts.append(path[:stop])
        total += stop
    xy = torch.cat(pts)[:num].float() if pts else torch.zeros(0, 2)
    sizes = 1.0 + torch.rand(num, generator=g) * 30.0
    return xy, sizes


class _DenseBottleneck(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, expansion: int = 4) -> None:
        super().__init__()
        p = cout // expansion
        self.body = nn.Sequential(
            nn.Conv2d(cin, p, 1, bias=False), nn.BatchNorm2d(p), nn.ReLU(),
            nn.Conv2d(p, p, 3, stride, 1, bias=False), nn.BatchNorm2d(p), nn.ReLU(),
            nn.Conv2d(p, cout, 1, bias=False), nn.BatchNorm2d(cout),
        )  # fmt: skip
        self.skip = (
            nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
            if stride != 1 or cin != cout
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + self.skip(x))


class DenseResNetStack(nn.Module):
    """The descriptor's architecture with dense layers over the whole image (the benchmark's reference).

    Same depth and widths as ``SparseResNetDescriptor(**kwargs)`` defaults: 3x3 stem, 2x2 max pool,
    bottlenecks, 3x3 stride-2 transposed convs back to full resolution, L2 normalisation over channels.

    Shape:
        ``forward(image (B, C, H, W)) -> (B, D, H', W')`` with H' = H when H is a multiple of 16.
    """

    def __init__(
        self,
        in_channels: int = 1,
        descriptor_dim: int = 256,
        stem_width: int = 8,
        block_widths: tuple[int, ...] = (32, 64, 128, 256),
        block_strides: tuple[int, ...] = (1, 2, 2, 2),
        decoder_widths: tuple[int, ...] = (128, 128, 128),
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = [
            nn.Conv2d(in_channels, stem_width, 3, 1, 1, bias=False), nn.BatchNorm2d(stem_width), nn.ReLU(),
            nn.MaxPool2d(2),
        ]  # fmt: skip
        width = stem_width
        for w, s in zip(block_widths, block_strides):
            layers.append(_DenseBottleneck(width, w, s))
            width = w
        widths = [width, *decoder_widths, descriptor_dim]
        for i, (a, b) in enumerate(itertools.pairwise(widths)):
            layers.append(nn.ConvTranspose2d(a, b, 3, 2, 1, output_padding=1))
            if i < len(decoder_widths):
                layers += [nn.BatchNorm2d(b), nn.ReLU()]
        self.net = nn.Sequential(*layers)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.net(image), dim=1)


def _worker(kind: str, n: int, args: argparse.Namespace) -> dict:
    """One configuration in this (fresh) process: peak memory of the first call, then median time."""
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    size = args.image
    xy, sizes = random_curve_keypoints(n, size, size)
    shipped = Coffee.from_pretrained().model if args.architecture == "shipped" else None
    config = {} if shipped is None else shipped.config["descriptor"]
    if kind == "sparse":
        model = (SparseResNetDescriptor() if shipped is None else shipped.descriptor).to(device)
        kp, feats = xy[None].to(device), sizes[None].to(device)
        mask = torch.ones(1, n, dtype=torch.bool, device=device)
        call = lambda: model(kp, feats, mask, (size, size))
    else:
        widths = ("descriptor_dim", "stem_width", "block_widths", "decoder_widths")
        model = DenseResNetStack(**{k: tuple(v) if isinstance(v, list) else v
                                    for k, v in config.items() if k in widths}).to(device)  # fmt: skip
        image = torch.zeros(1, 1, size, size, device=device)
        ij = xy.round().long().clamp(0, size - 1)
        image[0, 0, ij[:, 1], ij[:, 0]] = torch.atan(sizes).to(device)
        ij = ij.to(device)
        call = lambda: model(image)[0, :, ij[:, 1], ij[:, 0]].T  # descriptors read at the keypoints
    model.train(args.train)
    params = [p for p in model.parameters() if p.requires_grad]

    def step() -> None:
        if args.train:
            out = call()
            torch.autograd.grad(out.square().sum(), params)
        else:
            with torch.no_grad():
                call()
        if device.type == "cuda":
            torch.cuda.synchronize()

    with PeakMemory(device) as memory:
        step()
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    times.sort()
    return {
        "kind": kind,
        "n": n,
        "ms": 1e3 * times[len(times) // 2],
        "ms_min": 1e3 * times[0],
        "peak_mb": memory.peak_mib,
    }


def _spawn(kind: str, n: int, argv: list[str]) -> dict:
    cmd = [sys.executable, "-m", "coffee.bench", "descriptor", *argv, "--worker", kind, str(n)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"benchmark worker {kind} N={n} failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m coffee.bench descriptor", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 2048, 8192], help="keypoint counts N")
    parser.add_argument("--image", type=int, default=512, help="grid side in pixels")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per configuration (median)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (both sides)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--train", action="store_true", help="time forward + backward in train mode")
    parser.add_argument("--no-dense", action="store_true", help="skip the dense reference")
    parser.add_argument(
        "--architecture",
        choices=("shipped", "paper"),
        default="shipped",
        help="the shipped model's descriptor (its weights), or the paper's 256-d one (random weights)",
    )
    parser.add_argument("--worker", nargs=2, metavar=("KIND", "N"), help=argparse.SUPPRESS)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(_worker(args.worker[0], int(args.worker[1]), args)))
        return
    forward = [a for a in argv if a not in ("--worker",)]
    mode = "forward+backward, train mode" if args.train else "inference (eval, no_grad)"
    machine = (
        torch.cuda.get_device_name() if args.device.startswith("cuda") else f"CPU, {os.cpu_count()} cores"
    )
    print(
        f"descriptor benchmark ({args.architecture} descriptor): {args.image}x{args.image} grid, {mode}, "
        f"{args.threads} threads, {machine}"
    )
    print(
        f"({platform.processor() or platform.machine()}, torch {torch.__version__}); median of {args.repeats}"
    )
    print("peak memory: " + ("torch.cuda.max_memory_allocated delta" if args.device.startswith("cuda")
                             else "peak RSS delta of the first call, fresh process per row"))  # fmt: skip
    dense = None if args.no_dense else _spawn("dense", args.sizes[0], forward)
    cols = ["sparse ms", "sparse MB", "dense ms", "dense MB"]
    header = f"{'N':>6} | " + " | ".join(f"{c:>9}" for c in cols) + f" | {'speed-up':>8}"
    print(header)
    print("-" * len(header))
    for n in args.sizes:
        s = _spawn("sparse", n, forward)
        if dense is None:
            print(f"{n:>6} | {s['ms']:>9.1f} | {s['peak_mb']:>9.1f} | {'-':>9} | {'-':>9} | {'-':>8}")
        else:
            ratio = dense["ms"] / s["ms"]
            print(
                f"{n:>6} | {s['ms']:>9.1f} | {s['peak_mb']:>9.1f} | {dense['ms']:>9.1f} | "
                f"{dense['peak_mb']:>9.1f} | {ratio:>7.1f}x"
            )
    if dense is not None:
        print("(the dense stack costs the same for every N: it convolves all pixels; it ran once)")
