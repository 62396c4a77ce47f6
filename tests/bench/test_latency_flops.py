"""Fraction-of-peak columns and bf16 detection of flowpolicies-bench latency, on hand-computable inputs."""

import pytest
import torch

from lerobot_flowpolicies.bench import latency as lat


def test_linear_flops_forward_and_backward_hand_computed():
    layer = torch.nn.Linear(7, 5)
    x = torch.randn(3, 7)
    # forward: one (3 x 7) @ (7 x 5) matmul = 2 * 3 * 7 * 5 multiply-adds counted as 2 FLOPs each
    with torch.no_grad():
        assert lat.count_flops(lambda: layer(x)) == 2 * 3 * 7 * 5
    # + backward: grad of the input (3x5 @ 5x7) and of the weight (5x3 @ 3x7), each as many again
    xg = torch.randn(3, 7, requires_grad=True)
    assert lat.count_flops(lambda: layer(xg).sum().backward()) == 3 * (2 * 3 * 7 * 5)
    conv = torch.nn.Conv1d(2, 4, kernel_size=3, bias=False)
    with torch.no_grad():  # output length 8 - 3 + 1 = 6: 2 * (4 * 6) outputs * (2 * 3) taps
        assert lat.count_flops(lambda: conv(torch.randn(1, 2, 8))) == 2 * 4 * 6 * 2 * 3


def test_fraction_of_peak_hand_computed():
    assert lat.fraction_of_peak(2e9, 1.0, 4.0) == pytest.approx(0.5)  # 2 GFLOP in 1 s on a 4 GFLOP/s machine
    assert lat.fraction_of_peak(3e6, 1e-3, 6.0) == pytest.approx(0.5)  # 3 MFLOP in 1 ms = 3 GFLOP/s
    assert lat.fraction_of_peak(None, 1.0, 4.0) is None and lat.fraction_of_peak(1.0, 1.0, None) is None


def test_matmul_peak_is_a_positive_rate():
    assert lat.matmul_peak_gflops(n=64, repeats=2, rounds=1) > 0


CPUINFO = "processor\t: 0\nflags\t\t: fpu sse avx2 avx512f {extra}\nmodel name\t: test\n"


def test_bf16_detection_reads_the_flags_never_assumes():
    yes = lat.cpu_bf16_support(CPUINFO.format(extra="avx512_bf16"))
    no = lat.cpu_bf16_support(CPUINFO.format(extra="avx512vl"))
    amx = lat.cpu_bf16_support(CPUINFO.format(extra="amx_bf16 amx_tile"))
    assert yes["avx512_bf16"] and yes["native_bf16"] and not yes["amx_bf16"]
    assert not no["native_bf16"] and amx["native_bf16"]
    assert yes["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert not lat.cpu_bf16_support("")["native_bf16"]


def test_autocast_option_resolution_and_errors():
    yes = lat.cpu_bf16_support(CPUINFO.format(extra="avx512_bf16"))
    no = lat.cpu_bf16_support(CPUINFO.format(extra=""))
    assert lat.resolve_autocast("off", yes) is None
    assert lat.resolve_autocast("auto", yes) == "bf16" and lat.resolve_autocast("auto", no) is None
    assert lat.resolve_autocast("bf16", yes) == "bf16"
    with pytest.raises(
        RuntimeError, match=r"--autocast=bf16: this CPU reports no native bf16 \(avx512_bf16=False"
    ):
        lat.resolve_autocast("bf16", no)
    with pytest.raises(ValueError, match="--autocast must be one of off, auto, bf16; got 'fp8'"):
        lat.resolve_autocast("fp8", yes)


def test_autocast_off_on_the_command_line_is_the_string_off():
    """draccus reads `off` as YAML's false; the flag every latency row's command records must still parse."""
    from lerobot_flowpolicies.bench.cli import _parse
    from lerobot_flowpolicies.bench.configs import LatencyConfig

    for flag, mode in (("--autocast=off", "off"), ("--autocast=auto", "auto"), ("--autocast=bf16", "bf16")):
        cfg = _parse(LatencyConfig, [flag])
        assert cfg.autocast == mode and lat.resolve_autocast(cfg.autocast, {"native_bf16": True}) == (
            None if mode == "off" else "bf16"
        )


def test_bf16_autocast_context_changes_matmul_dtype_only_when_asked():
    a = torch.randn(4, 4)
    with lat._amp("cpu", "bf16"):
        assert (a @ a).dtype == torch.bfloat16
    with lat._amp("cpu", None):
        assert (a @ a).dtype == torch.float32


def test_report_fraction_of_peak_column():
    from lerobot_flowpolicies.bench.report import _peak

    assert _peak({"chunk_fraction_of_peak": 0.031, "train_fraction_of_peak": 0.12}) == "3.1% / 12.0%"
    assert _peak({"chunk_fraction_of_peak": 0.031, "train_fraction_of_peak": None}) == "3.1% / –"
    assert _peak({"speedup": 4.2}) == "–"  # rows measured before the column


def test_a_latency_rows_command_parses_back_to_the_same_measurement():
    """The row's ``command`` is what a reader reruns: through a shell and the CLI parser it must give the
    same settings (lists with spaces and quotes, ``--autocast=off``)."""
    import shlex

    from lerobot_flowpolicies.bench.cli import _parse
    from lerobot_flowpolicies.bench.configs import LatencyConfig

    cfg = LatencyConfig(
        policies=["3dfa_cpu", "3dfa_cpu_euler1"],
        baselines=["diffusion_cpu", "act_cpu"],
        task="button-press-v3",
        devices=["cpu"],
        batch_sizes=[1, 4],
        train_iters=3,
        num_threads=1,
        autocast="off",
    )
    command = shlex.join(["flowpolicies-bench", "latency", *lat._cli_of(cfg)])
    words = shlex.split(command)
    assert words[:2] == ["flowpolicies-bench", "latency"]
    again = _parse(LatencyConfig, words[2:])
    for name in ("policies", "baselines", "reference", "task", "devices", "batch_sizes", "train_iters"):
        assert getattr(again, name) == getattr(cfg, name), name
    assert again.autocast == "off" and again.num_threads == 1
