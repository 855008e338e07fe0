"""The model card's measured tables (docs/MODEL.md), regenerated from the code and weights, and checked.

    python -m dsmnet_ros.tools.model_card --write    # rerun the card's `dsmnet evaluate` commands
                                                     # (about 3 min on 2 CPUs), rewrite its sections
    python -m dsmnet_ros.tools.model_card --check    # rerun the small subset (about 10 s) and compare
                                                     # it with the figures the card recorded (1e-6)

``--write`` replaces two marked sections of the card (``<!-- model_card:begin -->`` ...,
``<!-- model_card_check:begin -->`` ...; :mod:`dsmnet_ros.eval.results_doc`) and the
``docs/model_eval*.json``/``.md`` files, and records the commit (``git rev-parse --short HEAD``;
``+dirty`` when ``dsmnet_ros/`` has uncommitted changes) and the machine. Every figure except the
median times is deterministic for one commit, weights and machine (1 torch thread), so the subset
section is a fingerprint of the full run: ``test/test_model_card.py`` reruns it and fails when the
code or weights no longer give the card's figures, and checks that the card's tables are those of
the committed JSON files.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
CARD = REPO / "docs" / "MODEL.md"
SECTION = "model_card"
CHECK_SECTION = "model_card_check"
#: the card's held-out runs: (name, ``dsmnet evaluate`` arguments without the output files);
#: ``{data}`` is the held-out data directory, built by the first run
FULL_RUNS: tuple[tuple[str, list[str]], ...] = (
    ("model_eval", ["--generate", "--data-dir", "{data}", "--n-pairs", "100", "--n-sets", "50", "--iterations", "2"]),
    ("model_eval_t1", ["--data-dir", "{data}", "--n-pairs", "100", "--iterations", "1", "--regimes", "small",
                       "--skip-sampling"]),
    ("model_eval_windows_t2", ["--iterations", "2", "--regimes", "", "--skip-sampling", "--windows", "3"]),
    ("model_eval_windows_t1", ["--iterations", "1", "--regimes", "", "--skip-sampling", "--windows", "3"]),
)
#: the subset whose figures the card records in full precision and the test reruns
SUBSET_RUN = ["--generate", "--data-dir", "{data}", "--n-pairs", "5", "--n-sets", "3", "--iterations", "2"]
#: tolerance of the check (figures in their JSON units: deg, m, fractions, m^2)
TOLERANCE = 1e-6


def run_evaluate(arguments: list[str], data_dir: str | os.PathLike[str], json_path: Path,
                 markdown_path: Path) -> dict[str, Any]:
    """One ``dsmnet evaluate`` run in this process (its printout swallowed); returns its JSON."""
    from dsmnet_ros.tools import evaluate

    parser = argparse.ArgumentParser()
    evaluate.add_arguments(parser)
    argv = [a.replace("{data}", str(data_dir)) for a in arguments]
    args = parser.parse_args(argv + ["--json", str(json_path), "--markdown", str(markdown_path)])
    with contextlib.redirect_stdout(io.StringIO()):
        evaluate.run(args)
    return json.loads(json_path.read_text())


def command_line(arguments: list[str], data_dir: str, name: str | None) -> str:
    """The run as a shell command (what a reader types)."""
    words = ["dsmnet", "evaluate"] + [a.replace("{data}", data_dir) for a in arguments]
    if name is not None:
        words += ["--json", f"docs/{name}.json", "--markdown", f"docs/{name}.md"]
    return " ".join(w if w and " " not in w else f'"{w}"' for w in words)


def deterministic_figures(results: dict[str, Any], prefix: str = "") -> dict[str, float]:
    """Every numeric figure of an evaluate JSON except timings, by slash path."""
    out: dict[str, float] = {}
    for key, value in results.items():
        path = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, dict):
            out.update(deterministic_figures(value, path))
        elif isinstance(value, list):
            out.update(deterministic_figures({str(i): v for i, v in enumerate(value)}, path))
        elif isinstance(value, (int, float)) and not isinstance(value, bool) and "time" not in str(key):
            out[path] = float(value)
    return out


def compare(recorded: dict[str, float], rerun: dict[str, float], tolerance: float = TOLERANCE) -> list[str]:
    """One line per figure that is missing, new, or differs by more than ``tolerance``."""
    problems = [f"{k}: in the card, not in the rerun" for k in sorted(set(recorded) - set(rerun))]
    problems += [f"{k}: in the rerun, not in the card" for k in sorted(set(rerun) - set(recorded))]
    for k in sorted(set(recorded) & set(rerun)):
        a, b = recorded[k], rerun[k]
        if not (math.isclose(a, b, rel_tol=0.0, abs_tol=tolerance) or (math.isnan(a) and math.isnan(b))):
            problems.append(f"{k}: card {a!r}, rerun {b!r}")
    return problems


def commit() -> str:
    """``git rev-parse --short HEAD`` of the checkout, ``+dirty`` when dsmnet_ros/ differs from it."""
    try:
        head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--", "dsmnet_ros"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout: pass --commit)"
    return head + ("+dirty" if dirty else "")


def machine() -> str:
    """CPU model, cores, memory, torch and Python versions, in one line."""
    import torch

    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    memory = ""
    with contextlib.suppress(OSError, ValueError, IndexError):
        kb = int(Path("/proc/meminfo").read_text().split("MemTotal:")[1].split()[0])
        memory = f", {kb / 2**20:.0f} GiB"
    load = f", load average {os.getloadavg()[0]:.1f} at the start" if hasattr(os, "getloadavg") else ""
    return (f"{cpu}, {os.cpu_count()} CPUs{memory}{load}; torch {torch.__version__}, 1 thread; "
            f"Python {platform.python_version()}")


def subset_figures(data_dir: str | os.PathLike[str] | None = None) -> dict[str, float]:
    """Run :data:`SUBSET_RUN` and return its deterministic figures."""
    with tempfile.TemporaryDirectory(prefix="dsmnet_card_") as tmp:
        data = Path(data_dir) if data_dir is not None else Path(tmp) / "data"
        results = run_evaluate(SUBSET_RUN, data, Path(tmp) / "subset.json", Path(tmp) / "subset.md")
    return deterministic_figures(results)


def recorded_subset(card: Path = CARD) -> dict[str, float]:
    """The subset figures the card recorded (its ``model_card_check`` section's JSON block)."""
    from dsmnet_ros.eval.results_doc import read_section

    body = read_section(card, CHECK_SECTION)
    if body is None:
        raise SystemExit(f"{card}: no <!-- {CHECK_SECTION}:begin --> section; run --write")
    start, end = body.index("```json") + len("```json"), body.rindex("```")
    return {k: float(v) for k, v in json.loads(body[start:end]).items()}


def write(card: Path, docs: Path, commit_id: str, data_dir: str) -> None:
    """Rerun everything, write the JSON/markdown files and the card's two sections."""
    from dsmnet_ros.eval.results_doc import update_section

    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    where = machine()
    t0 = time.perf_counter()
    parts: list[str] = []
    commands: list[str] = []
    for name, arguments in FULL_RUNS:
        run_evaluate(arguments, data_dir, docs / f"{name}.json", docs / f"{name}.md")
        commands.append(command_line(arguments, data_dir, name))
        parts.append((docs / f"{name}.md").read_text().strip())
    full_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    subset = subset_figures()
    subset_s = time.perf_counter() - t1
    head = [
        "<!-- regenerated by `python -m dsmnet_ros.tools.model_card --write`: do not edit by hand -->",
        f"Produced at commit `{commit_id}` on {started}, on {where}; {full_s / 60:.1f} min for the four "
        "runs. Every figure but the median times is deterministic for one commit, weights file and "
        "machine. The commands (each writes the docs/ files it names; the first builds the held-out data):",
        "", "```bash", *commands, "```", ""]
    update_section(card, SECTION, "\n".join(head) + "\n" + "\n\n".join(parts))
    check = [
        "<!-- regenerated by `python -m dsmnet_ros.tools.model_card --write`: do not edit by hand -->",
        f"The check. At commit `{commit_id}`, the subset run `{command_line(SUBSET_RUN, '<tmp>', None)}` "
        f"({subset_s:.0f} s) gave these figures (timings left out). `test/test_model_card.py` reruns it and "
        f"fails when any figure differs by more than {TOLERANCE:g}; it also checks that the tables above "
        "are those of the committed docs/model_eval*.json.",
        "", "```json", json.dumps(subset, indent=1, sort_keys=True), "```"]
    update_section(card, CHECK_SECTION, "\n".join(check))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dsmnet_ros.tools.model_card", description=__doc__.split("\n")[0])
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--write", action="store_true", help="rerun the card's runs and rewrite its sections")
    mode.add_argument("--check", action="store_true", help="rerun the subset and compare it with the card")
    parser.add_argument("--card", default=str(CARD), help="the model card (default docs/MODEL.md)")
    parser.add_argument("--docs", default=None, help="where the model_eval*.json/.md go (default: the card's folder)")
    parser.add_argument("--data-dir", default="/tmp/dsmnet_eval_data", help="held-out data directory (built)")
    parser.add_argument("--commit", default=None, help="commit to record (default: git rev-parse --short HEAD)")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    card = Path(args.card)
    if args.write:
        write(card, Path(args.docs) if args.docs else card.parent, args.commit or commit(), args.data_dir)
        print(f"wrote the sections {SECTION!r} and {CHECK_SECTION!r} of {card}")
        return 0
    problems = compare(recorded_subset(card), subset_figures())
    for line in problems:
        print(f"model card: {line}", file=sys.stderr)
    print("model card: " + (f"{len(problems)} figures differ" if problems else "the subset reproduces the card"))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
