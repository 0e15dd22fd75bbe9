import json
import subprocess
import sys


def test_gsdt_version_and_info_print_parameters_and_gflops() -> None:
    out = subprocess.run([sys.executable, "-m", "service.cli", "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.strip().startswith("gsdt ")
    out = subprocess.run([sys.executable, "-m", "service.cli", "info", "--config", "paper", "--json"],
                         capture_output=True, text=True, check=True)
    info = json.loads(out.stdout)
    assert info["config"]["name"] == "paper" and info["config"]["num_gnn_layers"] == 3
    assert info["input"] == [1088, 608]
    assert 20_000_000 < info["parameters"] < 25_000_000
    assert 100 < info["gflops"] < 300
    bad = subprocess.run([sys.executable, "-m", "service.cli", "info", "--size", "100x50"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "multiples of 32" in bad.stderr
