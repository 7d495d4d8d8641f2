"""Speed and memory of DAE-Net's training step on this machine (paper Section 3.4 trains
for 8 hours on a V100; this file says what a CPU does with the same network).

Measures, in one run, and prints a table (and `--json FILE`):

- the machine's dense matmul peak (a large square `torch.matmul`), GFLOP/s, in float32 and,
  on a CPU with native bfloat16 (`config.cpu_has_native_bf16`), in bfloat16;
- for the toy configuration (trainer.py's defaults) and the paper's (N = 16, batch 16,
  8,192 points, 64^3 input, width 64): training steps per second (forward, backward,
  Adam), point-branch evaluations per second, and the step's floating-point work counted by
  `torch.utils.flop_counter` (every matmul and convolution, forward and backward) divided by
  its time, as a fraction of the peak, and the step's minor page faults (fresh memory that
  the step touches; `config.keep_freed_memory` keeps them near 0);
- (not with `--quick`) the paper's step again in a fresh process started with glibc's
  transparent huge pages (`GLIBC_TUNABLES=glibc.malloc.hugetlb=1`, HUGE_PAGES_TUNABLE): its
  activations come from the kernel every step, and 2 MB pages fault 512 times less often
  than 4 KB ones;
- the batched branches (one batched matmul per layer, `branches.py`) against a plain
  per-branch Python loop on the same weights, as a ratio of step times; and the branch layers
  as `branches.layer`'s oriented products against one plain `torch.baddbmm` each;
- (not with `--quick`) the peak resident memory and the time to reach test mIoU 0.90 of the
  default run, `python trainer.py`, read from its `history.json` (`test_miou` per era);
- with `--profile`, where the toy step's time goes (and, without `--quick`, the paper
  step's): `torch.profiler`'s self time per
  operator, summed into kinds (matmuls and convolutions, which do the counted work, against
  the activations, forward and backward, copies and the rest, which only move memory), and
  the default step's roofline (`roofline`; the paper step's too without `--quick`): its
  arithmetic at the peak, its memory traffic at a large copy's bandwidth, and its profile's
  time in matmuls, i.e. the fraction of the peak it would reach if every other operator were free.

    python bench.py [--quick] [--profile] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import replace

import torch
from torch.nn import functional as F
from torch.profiler import ProfilerActivity, profile
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten
from torch.utils.flop_counter import FlopCounterMode

import branches
from branches import DEFORMER_SLOPE, DAENet
from config import PAPER_SETTINGS, TrainConfig, cpu_has_native_bf16, fast_cpu_settings
from losses import total_loss
from precision import step_products
from trainer import new_optimizer, step_precision

PEAK_MATRIX = 2048  # side of the square matmul that measures the peak (large enough to saturate)
TARGET_MIOU = 0.90  # the quality clock: seconds until the default run's test mIoU reaches this


def best_seconds(fn, repeats: int, warmup: int = 1) -> float:
    """The fastest of `repeats` timed calls (after `warmup` untimed ones)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def matmul_peak_gflops(repeats: int = 5, dtype=torch.float32) -> float:
    a, b = (torch.randn(PEAK_MATRIX, PEAK_MATRIX, dtype=dtype) for _ in range(2))
    return 2 * PEAK_MATRIX ** 3 / best_seconds(lambda: torch.matmul(a, b), repeats) / 1e9


def batch_for(cfg: TrainConfig, gen: torch.Generator):
    R, B, P = cfg.voxel_resolution, cfg.batch_size, cfg.points_per_shape
    voxels = (torch.rand(B, R, R, R, generator=gen) > 0.7).float()
    points = torch.rand(B, P, 3, generator=gen) - 0.5
    values = (torch.rand(B, P, generator=gen) > 0.5).float()
    return voxels, points, values


def loop_forward(model: DAENet, voxels, points):
    """The same network as `branches.Branches.forward`, one branch at a time (the plain way)."""
    code = model.encoder(voxels)
    br = model.branches
    occ = []
    for i in range(br.n_branches):
        A = code.affine[:, i]  # (B, 3, 4)
        p_local = points @ A[..., :3].transpose(1, 2) + A[:, None, :, 3]  # (B, P, 3)
        d, g = br.deformer, br.template
        h = F.leaky_relu(p_local @ d.weights[0][i] + (code.latent[:, i] @ br.deformer_latent[i])[:, None]
                         + d.biases[0][i], DEFORMER_SLOPE)
        h = F.leaky_relu(h @ d.weights[1][i] + d.biases[1][i], DEFORMER_SLOPE)
        offsets = h @ d.weights[2][i] + d.biases[2][i]
        x = F.relu((p_local + offsets) @ g.weights[0][i] + g.biases[0][i])
        x = F.relu(x @ g.weights[1][i] + g.biases[1][i])
        G = torch.sigmoid(x @ g.weights[2][i] + g.biases[2][i]).squeeze(-1)  # (B, P)
        occ.append((code.existence[:, i, None] * G, offsets))
    O = torch.stack([o for o, _ in occ], 1)  # (B, N, P)
    return O.sum(1), O.max(1).values, torch.stack([d for _, d in occ], 1), code.existence


def step_fn(cfg: TrainConfig, model: DAENet, batch, loop: bool = False):
    optimizer = new_optimizer(model, cfg.lr)  # as trainer.Trainer makes it
    voxels, points, values = batch
    def step():
        with step_precision(cfg):  # as trainer.Trainer runs its forward pass
            o_sum, o_max, offsets, existence = forward(loop)
        loss, _ = total_loss(o_sum, o_max, values, offsets, existence, gamma=cfg.gamma)
        optimizer.zero_grad(set_to_none=True)
        with step_products(cfg):  # as trainer.Trainer runs its backward pass
            loss.backward()
        optimizer.step()

    def forward(loop):
        if loop:
            return loop_forward(model, voxels, points)
        out = model(voxels, points)
        return out.o_sum, out.o_max, out.offsets, out.existence
    return step


def paper_config() -> TrainConfig:
    """The paper's configuration (`trainer.py --paper`) without its time budget: a step, not a run."""
    return TrainConfig(**{k: v for k, v in PAPER_SETTINGS.items() if k != "minutes"})


def build_step(cfg: TrainConfig):
    """The model (seeded weights), a random batch and the training step of configuration cfg."""
    torch.manual_seed(0)
    model = DAENet(cfg.branches, cfg.voxel_resolution, cfg.encoder_width, cfg.hidden, cfg.deform)
    batch = batch_for(cfg, torch.Generator().manual_seed(0))
    return model, batch, step_fn(cfg, model, batch)


def minor_page_faults_per_step(step, steps: int = 5, warmup: int = 3) -> float:
    """Minor page faults (first touches of fresh pages, `getrusage`) of a typical call of
    `step`: the median over `steps` counted calls, after `warmup` uncounted ones (the heap
    grows to its size in the first few, and now and then later: one step in five or so of
    session 11's float32 toy step still grew it by a few thousand pages, which a mean would
    spread over every step); 0 where the OS does not count them. config.keep_freed_memory
    is what keeps them near 0 for the toy step."""
    for _ in range(warmup):
        step()
    counts = []
    for _ in range(steps):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        step()
        counts.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    return float(statistics.median(counts))


# Counted steps of the fresh-process count: nine, so that its median is a typical step's
# even when, as with session 11's float32 step, one step in five or so grows the heap.
PAGE_FAULT_STEPS = 9

# A fresh process that times nothing: it builds the default toy step and prints its minor
# page faults per step, with glibc's malloc as a process starts (argument "default") or after
# config.keep_freed_memory ("keep"; it prints None where there is no glibc mallopt).
PAGE_FAULTS_CHILD = """
import sys, torch
import bench
from config import TrainConfig, keep_freed_memory
torch.set_num_threads(1)
if sys.argv[1] == "keep" and not keep_freed_memory():
    print("None"); sys.exit()
print(bench.minor_page_faults_per_step(bench.build_step(TrainConfig())[2], steps=bench.PAGE_FAULT_STEPS))
"""


def toy_step_page_faults(*keeps: bool) -> list[float | None]:
    """Minor page faults per default toy step in a fresh child process for each of `keeps`,
    with glibc's default malloc settings (False) or config.keep_freed_memory's (True; None
    where the C library has no mallopt). Children, because the settings cannot be undone in
    this process; they run at once (one thread each, and a count is not a timing), which
    halves the wait: most of a child's time is importing torch."""
    children = [start_child(PAGE_FAULTS_CHILD, "keep" if keep else "default") for keep in keeps]
    return [None if out == "None" else float(out) for out in map(last_line, children)]


def start_child(script: str, *args: str, env: dict | None = None) -> subprocess.Popen:
    """`python -c script args...` started in a fresh process beside this file (so that it
    imports this project), its output captured."""
    return subprocess.Popen([sys.executable, "-c", script, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env,
                            cwd=os.path.dirname(os.path.abspath(__file__)))


def last_line(child: subprocess.Popen) -> str:
    """The last line a child started by `start_child` printed, once it has ended; a
    CalledProcessError (with its stderr) if it failed."""
    out, err = child.communicate()
    if child.returncode:
        raise subprocess.CalledProcessError(child.returncode, child.args, out, err)
    return out.splitlines()[-1].strip()


# glibc (2.35 and newer) tunable that madvises malloc's blocks as transparent huge pages,
# for kernels whose THP mode is "madvise" (this machine's:
# /sys/kernel/mm/transparent_hugepage/enabled): a page fault then maps 2 MB, not 4 KB. It is
# read when a process starts, so it is given to a child. It is for the paper-sized step,
# whose 537 MB activations are above any mmap threshold (config.MALLOC_MMAP_THRESHOLD): they
# come back from the kernel every step, 1.6 million faults of 4 KB. An older glibc ignores
# it, and the child's fault count says so.
HUGE_PAGES_TUNABLE = "glibc.malloc.hugetlb=1"

# A fresh process that times one paper-sized step (after one untimed one, in which the
# heap grows) with the settings trainer.py uses, and prints its time and page faults as JSON.
PAPER_STEP_CHILD = """
import json, resource, sys, time, torch
import bench
from config import fast_cpu_settings
fast_cpu_settings()
torch.set_num_threads(int(sys.argv[1]))
step = bench.build_step(bench.paper_config())[2]
step()
faults, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
step()
print(json.dumps({"step_ms": 1000 * (time.perf_counter() - t0),
                  "minor_page_faults_per_step": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults}))
"""


def paper_step_with_huge_pages(gflop_per_step: float, peak: float) -> dict:
    """{"step_ms", "minor_page_faults_per_step", "peak_fraction"} of the paper's float32 step
    (gflop_per_step of work, as counted in this process) in a child started with
    GLIBC_TUNABLES=HUGE_PAGES_TUNABLE, on as many threads as this process uses; the
    fraction is of `peak` (GFLOP/s)."""
    env = {**os.environ, "GLIBC_TUNABLES": HUGE_PAGES_TUNABLE}
    huge = json.loads(last_line(start_child(PAPER_STEP_CHILD, str(torch.get_num_threads()), env=env)))
    huge["peak_fraction"] = gflop_per_step / (huge["step_ms"] / 1000) / peak
    return huge


def step_flops(step) -> int:
    with FlopCounterMode(display=False) as counter:
        step()
    return counter.get_total_flops()


def measure_config(cfg: TrainConfig, peak: float, repeats: int, with_loop: bool,
                   warmup: int = 2) -> dict:
    model, batch, step = build_step(cfg)
    flops = step_flops(step)  # counting runs one step: it is the first warm-up step too
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    seconds = best_seconds(step, repeats, warmup=warmup)
    if repeats > 1:  # no warm-up: best_seconds has just run the step `warmup + repeats` times
        faults = minor_page_faults_per_step(step, warmup=0)
    else:  # a step of seconds (the paper's): the faults of the steps just timed, not 3 more
        faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / (warmup + repeats)
    result = {"steps_per_s": 1 / seconds, "step_ms": 1000 * seconds, "gflop_per_step": flops / 1e9,
              "minor_page_faults_per_step": faults,
              "gflops": flops / seconds / 1e9, "peak_fraction": flops / seconds / 1e9 / peak,
              "point_branch_evals_per_s": cfg.batch_size * cfg.points_per_shape * cfg.branches / seconds}
    if with_loop:
        loop_seconds = best_seconds(step_fn(cfg, model, batch, loop=True), repeats, warmup=2)
        result["loop_step_ms"] = 1000 * loop_seconds
        result["batched_vs_loop"] = loop_seconds / seconds
        with plain_layers():  # the same step with every branch layer one torch.baddbmm
            plain_seconds = best_seconds(step, repeats, warmup=2)
        result["plain_layers_step_ms"] = 1000 * plain_seconds
        result["oriented_vs_plain"] = plain_seconds / seconds
    return result


@contextmanager
def plain_layers():
    """Every branch layer as one plain torch.baddbmm, as before session 25 (and as bfloat16
    steps still are), instead of `branches.layer`'s oriented products; undone on exit."""
    oriented = branches.layer
    branches.layer = torch.baddbmm  # the same (bias, x, w) arguments, `layer`'s own fallback
    try:
        yield
    finally:
        branches.layer = oriented


# The kinds of operator a step's time is summed into (`profile_step`), by aten name. The
# counted FLOPs are all in MATMUL_OPS; everything else moves memory without counted work.
MATMUL_OPS = {"aten::bmm", "aten::baddbmm", "aten::mm", "aten::addmm", "aten::mkldnn_convolution",
              "aten::convolution_backward"}
ACTIVATION_OPS = {"aten::relu_", "aten::clamp_min_", "aten::leaky_relu_", "aten::sigmoid",
                  "aten::threshold_backward", "aten::leaky_relu_backward", "aten::sigmoid_backward"}
COPY_OPS = {"aten::copy_", "aten::clone", "aten::_to_copy"}
PROFILE_STEPS = 10  # profiled steps, after PROFILE_WARMUP untimed ones
PROFILE_WARMUP = 3
PROFILE_TOP = 8  # operators listed by name


def op_kind(name: str) -> str:
    if name in MATMUL_OPS:
        return "matmul"
    if name in ACTIVATION_OPS:  # forward and backward
        return "activation"
    if name in COPY_OPS:
        return "copy"
    return "other"


def profile_step(cfg: TrainConfig, steps: int = PROFILE_STEPS, warmup: int = PROFILE_WARMUP) -> dict:
    """Self CPU time per step of the step's operators: {"step_ms", "ops": [(name, ms)],
    "kinds": {kind: ms}}. Self times exclude the operators an operator calls, so they add up
    to the step (the profiler's own overhead included: the step runs slower under it)."""
    step = build_step(cfg)[2]
    for _ in range(warmup):
        step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            step()
    ops = sorted(((e.key, e.self_cpu_time_total / 1000 / steps) for e in prof.key_averages()
                  if e.self_cpu_time_total > 0), key=lambda kv: -kv[1])
    kinds: dict[str, float] = {}
    for name, ms in ops:
        kinds[op_kind(name)] = kinds.get(op_kind(name), 0.0) + ms
    return {"step_ms": sum(ms for _, ms in ops), "ops": ops, "kinds": kinds}


def print_profile(name: str, p: dict) -> None:
    total = p["step_ms"]
    print(f"profile of {name} ({total:.1f} ms/step under the profiler): " + ", ".join(
        f"{kind} {100 * ms / total:.0f}%" for kind, ms in sorted(p["kinds"].items(), key=lambda kv: -kv[1])))
    for op, ms in p["ops"][:PROFILE_TOP]:
        print(f"  {op:32s} {ms:7.2f} ms  {100 * ms / total:4.1f}%  ({op_kind(op)})")


# ----------------------------------------------------------------------------- the roofline
# A step can be no faster than its arithmetic at the matmul peak, nor than its memory traffic
# at the memory's bandwidth. Traffic: what each operator reads and writes, counted as if every
# tensor came from memory once per operator (views move nothing; an in-place operator's
# tensor counts once), against a large copy's bandwidth (COPY_BYTES read and written).
COPY_BYTES = 256 * 2**20  # 256 MB: far larger than any cache, as the step's activations together are


class ByteTally(TorchDispatchMode):
    """Bytes per aten operator called inside it (the dispatch hook FlopCounterMode is built
    on): the distinct tensors it reads and writes, views left out."""

    def __init__(self):
        super().__init__()
        self.bytes: dict[str, int] = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        view = not func._schema.is_mutable and any(r.alias_info for r in func._schema.returns)
        if not view:
            name = func._schema.name  # e.g. "aten::bmm"
            tensors = {id(t): t for t in tree_flatten((args, kwargs, out))[0] if isinstance(t, torch.Tensor)}
            self.bytes[name] = self.bytes.get(name, 0) + sum(
                t.numel() * t.element_size() for t in tensors.values())
        return out


def copy_bandwidth_gbs(repeats: int = 5) -> float:
    """GB/s that a large tensor copy reads plus writes."""
    a = torch.ones(COPY_BYTES // 4)
    b = torch.empty_like(a)
    return 2 * COPY_BYTES / best_seconds(lambda: b.copy_(a), repeats) / 1e9


def roofline(cfg: TrainConfig, gflop_per_step: float, profile: dict, peak: float,
             bandwidth: float) -> dict:
    """The step's two floors, per step: its arithmetic (`gflop_per_step`, as `measure_config`
    counted it) at `peak` GFLOP/s and its traffic at `bandwidth` GB/s (one step tallied, after
    an untallied one, in which Adam makes its state); and, from its `profile` (`profile_step`),
    the time of its matmuls and convolutions (MATMUL_OPS) with the fraction of the peak the
    step would reach if every other operator took no time."""
    step = build_step(cfg)[2]
    step()
    with ByteTally() as tally:
        step()
    traffic, matmul_ms = sum(tally.bytes.values()), profile["kinds"]["matmul"]
    return {"gflop_per_step": gflop_per_step, "mb_per_step": traffic / 1e6,
            "arithmetic_ms": gflop_per_step / peak * 1e3, "traffic_ms": traffic / bandwidth / 1e6,
            "matmul_ms": matmul_ms, "matmul_only_peak_fraction": gflop_per_step / matmul_ms * 1e3 / peak}


def print_roofline(name: str, r: dict, peak: float, bandwidth: float) -> None:
    print(f"roofline of {name}: {r['gflop_per_step']:.2f} GFLOP and {r['mb_per_step']:.0f} MB a step, "
          f"{r['arithmetic_ms']:.1f} ms at the {peak:.1f} GFLOP/s peak and {r['traffic_ms']:.1f} ms at "
          f"{bandwidth:.1f} GB/s; its matmuls alone take {r['matmul_ms']:.1f} ms: "
          f"{100 * r['matmul_only_peak_fraction']:.1f}% of the peak if all else took no time")


# How often the default run's /proc/<pid>/status is read for its memory high-water mark.
RSS_POLL_SECONDS = 0.5


def high_water_mb(pid: int) -> float | None:
    """VmHWM of a live process (Linux: the peak resident memory of its own image, in MB);
    None where /proc is not there or the process has gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024  # kB -> MB
    except OSError:
        pass
    return None


def default_run(out_dir: str) -> dict:
    """Peak memory and the quality clock of the default `python trainer.py`, in a child process.

    The peak is the child's own VmHWM, read while it runs. Not getrusage(RUSAGE_CHILDREN):
    Linux carries the parent's high-water mark across fork and exec into the child's
    ru_maxrss, so after the paper-sized step above it reported 3.9 GB for a run that peaks
    below 1 GB. Without /proc (not Linux) that overestimate is the fallback."""
    cmd = [sys.executable, "trainer.py", "--out", out_dir, "--no-figures"]
    child = subprocess.Popen(cmd, cwd=os.path.dirname(os.path.abspath(__file__)))
    peak_rss_mb = None
    while child.poll() is None:  # VmHWM only grows: the last reading is the peak so far
        peak_rss_mb = high_water_mb(child.pid) or peak_rss_mb
        time.sleep(RSS_POLL_SECONDS)
    if child.returncode:
        raise subprocess.CalledProcessError(child.returncode, cmd)
    if peak_rss_mb is None:
        peak_rss_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # KiB
    with open(os.path.join(out_dir, "history.json")) as f:
        history = json.load(f)
    reached = [r for r in history if r.get("test_miou", 0.0) >= TARGET_MIOU]
    return {"peak_rss_mb": peak_rss_mb,
            "time_to_miou_090_s": reached[0]["elapsed_s"] if reached else None,
            "final_test_miou": history[-1].get("test_miou")}


def step_peak(cfg: TrainConfig, peak: float, peak_bf16: float | None) -> float:
    """The peak a step of `cfg` is measured against: the bfloat16 one for a bfloat16 step where
    the CPU has native bfloat16 (`peak_bf16` not None), else the float32 one."""
    return peak_bf16 if cfg.bf16 and peak_bf16 is not None else peak


def other_precision(name: str, cfg: TrainConfig) -> str:
    """The entry name of configuration `name` in the precision it does not default to."""
    return f"{name}_{'fp32' if cfg.bf16 else 'bf16'}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Speed and memory of the training step.")
    ap.add_argument("--quick", action="store_true", help="a few repeats; skip the slow entries")
    ap.add_argument("--profile", action="store_true",
                    help="also print where the toy step's time goes, operator by operator")
    ap.add_argument("--json", default=None, help="also write the results to this file")
    args = ap.parse_args(argv)
    fast_cpu_settings()  # as trainer.py does
    repeats = 3 if args.quick else 10
    peak = matmul_peak_gflops()
    # AMX / AVX512-BF16 where the CPU has them. Without them a bfloat16 matmul is emulated, and
    # the large square one is no peak at all (0.3 GFLOP/s, a minute long, on session 25's AVX2
    # CPU, while the toy's smaller bfloat16 matmuls ran at 1.7): no bfloat16 peak is measured,
    # and a bfloat16 step's products run on float32 kernels instead (precision.py).
    peak_bf16 = matmul_peak_gflops(dtype=torch.bfloat16) if cpu_has_native_bf16() else None
    toy = TrainConfig()
    paper = paper_config()
    print(f"threads {torch.get_num_threads()}, matmul peak {peak:.1f} GFLOP/s (bfloat16: "
          + (f"{peak_bf16:.1f})" if peak_bf16 is not None else "no native bfloat16; its steps' products "
             "run on float32 kernels, precision.py, and are measured against the float32 peak)"), flush=True)
    results = {"threads": torch.get_num_threads(), "matmul_peak_gflops": peak,
               "matmul_peak_gflops_bf16": peak_bf16}
    # Each configuration in both precisions (trainer.py --bf16 / --no-bf16); a bf16 step's
    # fraction is of the bf16 peak (where there is one), with its fraction of the float32 peak beside it.
    runs = [run for name, cfg in (("toy", toy), ("paper", paper)) for run in
            ((name, cfg), (other_precision(name, cfg), replace(cfg, bf16=not cfg.bf16)))]
    if args.quick:  # the paper's step takes seconds: only its default precision
        results[runs.pop()[0]] = None
    for name, cfg in runs:
        slow = name.startswith("paper")  # seconds a step: one timed step after the counted one
        r = measure_config(cfg, step_peak(cfg, peak, peak_bf16), 1 if slow else repeats,
                           with_loop=name == "toy", warmup=0 if slow else 2)
        r["fp32_peak_fraction"] = r["gflops"] / peak
        faults = r["minor_page_faults_per_step"]
        results[name] = r
        print(f"{name:10s} N={cfg.branches} B={cfg.batch_size} P={cfg.points_per_shape} "
              f"R={cfg.voxel_resolution} H={cfg.hidden} {'bf16' if cfg.bf16 else 'fp32'}: "
              f"{r['step_ms']:.1f} ms/step, "
              f"{r['steps_per_s']:.2f} steps/s, {r['gflop_per_step']:.2f} GFLOP/step, "
              f"{r['gflops']:.1f} GFLOP/s = {100 * r['peak_fraction']:.1f}% of "
              f"{'the bf16' if cfg.bf16 and peak_bf16 is not None else 'the'} peak, "
              f"{r['point_branch_evals_per_s'] / 1e6:.1f} M point-branch evals/s"
              + ("" if faults is None else f", {faults:.0f} page faults/step"), flush=True)
    results["batched_vs_loop"] = results["toy"]["batched_vs_loop"]
    default, kept = toy_step_page_faults(False, True)
    results["toy_page_faults"] = {"glibc_default": default, "keep_freed_memory": kept}
    print(f"toy step in a fresh process: {default:.0f} minor page faults/step with glibc's "
          f"default malloc settings, " + ("no mallopt here" if kept is None else
                                          f"{kept:.0f} with config.keep_freed_memory"))
    results["paper_huge_pages"] = None  # two more paper steps, in a child: not with --quick
    if not args.quick:
        results["paper_huge_pages"] = huge = paper_step_with_huge_pages(
            results["paper"]["gflop_per_step"], peak)
        print(f"paper step in a fresh process with GLIBC_TUNABLES={HUGE_PAGES_TUNABLE}: "
              f"{huge['step_ms']:.1f} ms/step = {100 * huge['peak_fraction']:.1f}% of the peak, "
              f"{huge['minor_page_faults_per_step']:.0f} page faults/step")
    print(f"batched branches vs a per-branch loop: {results['batched_vs_loop']:.2f}x faster "
          f"({results['toy']['loop_step_ms']:.1f} vs {results['toy']['step_ms']:.1f} ms/step)")
    results["oriented_vs_plain"] = results["toy"]["oriented_vs_plain"]
    print(f"branch layers as oriented products vs plain baddbmm: {results['oriented_vs_plain']:.2f}x "
          f"faster ({results['toy']['plain_layers_step_ms']:.1f} vs {results['toy']['step_ms']:.1f} "
          f"ms/step" + ("; a bfloat16 step keeps baddbmm, so both are the same code)" if toy.bf16 else ")"))
    if args.profile:  # both precisions of the toy step; the paper's (seconds a step) without --quick
        for name, cfg in runs[:2]:
            results[f"{name}_profile"] = p = profile_step(cfg)
            print_profile(name, p)
        if not args.quick:
            results["paper_profile"] = p = profile_step(paper, steps=1, warmup=1)
            print_profile("paper", p)
        results["copy_bandwidth_gbs"] = bandwidth = copy_bandwidth_gbs()
        for name, cfg in runs[:1] + ([] if args.quick else runs[2:3]):  # default precisions
            top = step_peak(cfg, peak, peak_bf16)
            results[f"{name}_roofline"] = r = roofline(cfg, results[name]["gflop_per_step"],
                                                       results[f"{name}_profile"], top, bandwidth)
            print_roofline(name, r, top, bandwidth)
    results.update({"peak_rss_mb": None, "time_to_miou_090_s": None})
    if not args.quick:
        with tempfile.TemporaryDirectory() as tmp:
            results.update(default_run(os.path.join(tmp, "run")))
        t = results["time_to_miou_090_s"]
        print(f"default run: peak RSS {results['peak_rss_mb']:.0f} MB, test mIoU "
              f"{results['final_test_miou']:.3f}, reached {TARGET_MIOU} "
              + (f"after {t:.0f} s" if t is not None else "never"))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
