"""The README's speed table from one command: runs the train-step and CPU-deployment benchmarks
(or reads their JSON lines) and prints the table, naming the machine and the date.

    python benchmarks/speed_table.py                    # runs both (several minutes on 2 cores)
    python benchmarks/speed_table.py --from train_step.jsonl cpu_deployment.jsonl

The benchmarks run with the README's settings: ``train_step.py --torch_malloc both`` (batch 8,
240x320, float32) and ``cpu_deployment.py --batch_sizes 1 8 --iters 5 --warmup 2``; the official
rows need torch and a clone of the official code (``--official_repo`` of each benchmark).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys

HERE = pathlib.Path(__file__).resolve().parent
RUNS = {
    "train_step": [str(HERE / "train_step.py"), "--torch_malloc", "both"],
    "cpu_deployment": [str(HERE / "cpu_deployment.py"), "--batch_sizes", "1", "8", "--iters",
                       "5", "--warmup", "2"],
}
# cpu_deployment's row names of before 2026-12-25
OLD_ROWS = {"jax fp32 forward": "jax fp32", "official torch fp32 forward": "torch fp32"}


def last_json_line(text: str, source: str) -> dict:
    """The benchmark's result: the last line of its output that parses as a JSON object."""
    for line in reversed(text.splitlines()):
        line = line.strip()
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                continue
    raise SystemExit(f"error: {source}: no JSON result line (expected the benchmark's last line)")


def run(name: str) -> dict:
    proc = subprocess.run([sys.executable, *RUNS[name]], capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"error: benchmarks/{name}.py failed ({proc.returncode}): "
                         f"{proc.stderr.strip().splitlines()[-1:]}")
    return last_json_line(proc.stdout, f"benchmarks/{name}.py")


def _cell(value, fmt: str) -> str:
    return "" if value is None else fmt.format(value)


def table(train: dict, deploy: dict) -> str:
    """Markdown: the machine line, then train step and forward rows for this project, the
    exported model under OpenVINO f32 and the official PyTorch model."""
    machine = train["machine"]
    t, d = train["figures"], deploy["figures"]["ms_per_batch"]

    def ms(row: str, batch: int):
        for name in (row, OLD_ROWS.get(row)):  # OLD_ROWS: lines written before the rename
            if name in d:
                return d[name].get(str(batch))
        return None

    lines = [
        f"{machine['cpu']}, {machine['cores']} cores, jax {machine['jax']}, {train['date']}; "
        f"batch {t['batch']} at {t['height']}x{t['width']}, {t['dtype']}:",
        "",
        "| | this project (JAX) | exported, OpenVINO f32 | official PyTorch fp32 |",
        "|---|---|---|---|",
        "| train step, batch 8: median step, peak RSS | "
        f"{_cell(t.get('step_s_median'), '{:.2f} s')}, "
        f"{_cell(t.get('peak_rss_mib'), '{:,.0f} MiB')} | | "
        f"{_cell(t.get('torch_step_s_median'), '{:.2f} s')}, "
        f"{_cell(t.get('torch_peak_rss_mib'), '{:,.0f} MiB')} |",
    ]
    for batch, label in ((1, "forward, ms per frame at batch 1"),
                         (8, "forward, ms per batch of 8")):
        lines.append(f"| {label} | {_cell(ms('jax fp32 forward', batch), '{:.0f}')} | "
                     f"{_cell(ms('openvino f32 forward', batch), '{:.0f}')} | "
                     f"{_cell(ms('official torch fp32 forward', batch), '{:.0f}')} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--from", dest="sources", nargs=2, metavar=("TRAIN_STEP", "CPU_DEPLOYMENT"),
                   help="files holding the two benchmarks' output instead of running them")
    args = p.parse_args(argv)
    if args.sources:
        train, deploy = (last_json_line(pathlib.Path(f).read_text(), f) for f in args.sources)
    else:
        train, deploy = run("train_step"), run("cpu_deployment")
    print(table(train, deploy))


if __name__ == "__main__":
    main()
