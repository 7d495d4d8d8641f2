"""bench.py --quick keeps working and writes the JSON other tools read (no timing asserted)."""
import json
import platform

import pytest

import bench
from config import PAPER_SETTINGS, TrainConfig, cpu_has_native_bf16


def huge_pages_can_be_asked_for() -> bool:
    """glibc knows bench.HUGE_PAGES_TUNABLE (2.35 and newer) and the kernel hands out
    transparent huge pages to a process that asks (madvise) or always."""
    lib, version = platform.libc_ver()
    if lib != "glibc" or tuple(int(x) for x in version.split(".")[:2]) < (2, 35):
        return False
    try:
        with open("/sys/kernel/mm/transparent_hugepage/enabled") as f:
            mode = f.read()
    except OSError:
        return False
    return "[madvise]" in mode or "[always]" in mode


def test_quick_bench_writes_every_entry(tmp_path):
    out = tmp_path / "bench.json"
    assert bench.main(["--quick", "--profile", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["matmul_peak_gflops"] > 0
    if cpu_has_native_bf16():
        assert r["matmul_peak_gflops_bf16"] > 0
    else:  # emulated bfloat16 has no peak worth the name: its steps are measured against float32's
        assert r["matmul_peak_gflops_bf16"] is None
    toy, paper = TrainConfig(), TrainConfig(**PAPER_SETTINGS)
    assert not paper.bf16 and bench.other_precision("paper", paper) == "paper_bf16"
    assert r["paper_bf16"] is None  # slow: skipped with --quick
    for name in ("toy", "paper", bench.other_precision("toy", toy)):
        assert r[name]["steps_per_s"] > 0 and 0 < r[name]["peak_fraction"] < 1
        assert r[name]["gflop_per_step"] > 0
    assert r["batched_vs_loop"] > 0 and r["oriented_vs_plain"] > 0
    assert r["toy_page_faults"]["glibc_default"] >= 0
    assert r["paper"]["minor_page_faults_per_step"] >= 0  # of the one timed step
    assert r["paper_huge_pages"] is None  # slow (two paper steps in a child): not with --quick
    # what the full run adds: the paper step with huge pages
    huge = bench.paper_step_with_huge_pages(r["paper"]["gflop_per_step"], r["matmul_peak_gflops"])
    assert huge["step_ms"] > 0 and 0 < huge["peak_fraction"] < 1
    assert huge["minor_page_faults_per_step"] >= 0
    if huge_pages_can_be_asked_for() and r["paper"]["minor_page_faults_per_step"] > 100_000:
        # 2 MB pages instead of 4 KB: far fewer faults (1.6 million -> 11 thousand here)
        assert huge["minor_page_faults_per_step"] < r["paper"]["minor_page_faults_per_step"] / 10
    assert r["time_to_miou_090_s"] is None and r["peak_rss_mb"] is None  # slow entries skipped
    for name in ("toy", bench.other_precision("toy", toy)):  # --profile: both toy precisions
        assert r[f"{name}_profile"]["kinds"]["matmul"] > 0
    roof = r["toy_roofline"]  # --profile: the default toy step's roofline
    assert r["copy_bandwidth_gbs"] > 0 and "paper_roofline" not in r  # the paper's: full run only
    assert roof["gflop_per_step"] == pytest.approx(r["toy"]["gflop_per_step"])
    assert roof["mb_per_step"] > 0 and roof["matmul_ms"] > 0 and 0 < roof["matmul_only_peak_fraction"]


def test_plain_layers_swaps_the_branch_layers_and_puts_them_back():
    import branches
    oriented = branches.layer
    with bench.plain_layers():
        assert branches.layer is not oriented
    assert branches.layer is oriented


def test_a_bf16_step_is_measured_against_the_bf16_peak_only_where_there_is_one():
    fp32, bf16 = TrainConfig(bf16=False), TrainConfig(bf16=True)
    assert bench.step_peak(bf16, 90.0, 400.0) == 400.0
    assert bench.step_peak(bf16, 90.0, None) == 90.0  # no native bfloat16 (session 25's AVX2 CPU)
    assert bench.step_peak(fp32, 90.0, 400.0) == 90.0


def tiny_config() -> TrainConfig:
    """A step of milliseconds that still has every kind of operator of the default one."""
    return TrainConfig(branches=2, hidden=8, encoder_width=2, batch_size=2, points_per_shape=16,
                       bf16=False)


def test_profile_kinds_add_up_to_the_step():
    """Every operator's self time lands in exactly one kind, and the kinds add up to the step;
    a model with branches has batched matmuls, and its ReLUs have a backward."""
    cfg = tiny_config()
    p = bench.profile_step(cfg, steps=2)
    assert abs(sum(p["kinds"].values()) - p["step_ms"]) < 1e-6 * max(1.0, p["step_ms"])
    names = {name for name, _ in p["ops"]}
    assert {"aten::baddbmm", "aten::threshold_backward"} <= names
    assert bench.op_kind("aten::bmm") == "matmul" and bench.op_kind("aten::copy_") == "copy"
    assert bench.op_kind("aten::threshold_backward") == "activation"
    assert bench.op_kind("aten::add") == "other"


def test_byte_tally_counts_the_bytes_of_each_operator_by_hand():
    """(4 x 8) @ (8 x 2) reads 32 + 16 floats and writes 8: 56 floats, 224 bytes; a transpose
    is a view and moves nothing; an in-place ReLU's tensor (4 x 2) counts once, 32 bytes."""
    import torch
    a, b = torch.randn(4, 8), torch.randn(8, 2)
    with bench.ByteTally() as tally:
        c = torch.mm(a, b).t()
        torch.relu_(c)
    assert tally.bytes == {"aten::mm": 224, "aten::relu_": 32}


def test_roofline_of_a_tiny_step_is_its_flop_count_over_the_given_peak():
    cfg = tiny_config()
    profile = {"kinds": {"matmul": 4.0, "other": 1.0}}  # ms per step
    gflop = bench.step_flops(bench.build_step(cfg)[2]) / 1e9
    r = bench.roofline(cfg, gflop, profile, peak=1.0, bandwidth=2.0)  # 1 GFLOP/s and 2 GB/s
    assert r["arithmetic_ms"] == pytest.approx(1000 * r["gflop_per_step"])
    assert r["traffic_ms"] == pytest.approx(1000 * r["mb_per_step"] / 1000 / 2)
    assert r["mb_per_step"] > 0 and r["matmul_ms"] == 4.0
    assert r["matmul_only_peak_fraction"] == pytest.approx(r["gflop_per_step"] / 0.004)


def test_flop_count_of_a_known_step_matches_hand_count():
    import torch
    # one (4 x 8) @ (8 x 2) matmul forward: 2 * 4 * 8 * 2 = 128 FLOP; backward of both operands 256
    a, b = torch.randn(4, 8, requires_grad=True), torch.randn(8, 2, requires_grad=True)
    assert bench.step_flops(lambda: (a @ b).sum().backward()) == 128 + 256


def test_high_water_mark_of_a_live_and_a_gone_process():
    """A child that holds 200 MB reads about 200 MB, whatever this (possibly much larger)
    test process holds; once it has exited there is no reading and no error."""
    import subprocess
    import sys

    hold = "b = bytearray(200 * 2**20); print('ready', flush=True); input()"
    child = subprocess.Popen([sys.executable, "-c", hold], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "ready"
    peak = bench.high_water_mb(child.pid)
    child.communicate("\n")
    if peak is None:  # no /proc here (not Linux): nothing to compare
        return
    assert 190 < peak < 600, peak
    assert bench.high_water_mb(child.pid) is None


def test_keeping_freed_memory_stops_the_toy_steps_page_faults():
    """Each child process starts with glibc's own malloc settings; the toy step's activations
    (1-13 MB) then fault in as fresh pages every step, unless config.keep_freed_memory ran."""
    with_keep, without = bench.toy_step_page_faults(True, False)
    if with_keep is None:
        pytest.skip("no glibc mallopt here: nothing to keep")
    if without < 1000:
        pytest.skip(f"this malloc did not fault much without the setting ({without:.0f}/step)")
    assert with_keep < without / 5, (with_keep, without)
