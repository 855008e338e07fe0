"""The model card (docs/MODEL.md) against a rerun (issue 17): its recorded subset figures must
come out of the current code and weights again, and its tables must be those of the committed
docs/model_eval*.json. Regenerate both with ``python -m dsmnet_ros.tools.model_card --write``."""
from __future__ import annotations

import json

import pytest
import torch

from dsmnet_ros.eval.model_eval import registration_table, sampling_table, windows_table
from dsmnet_ros.eval.results_doc import read_section
from dsmnet_ros.tools import model_card


def test_the_cards_subset_figures_reproduce_to_1e_6():
    recorded = model_card.recorded_subset()
    assert len(recorded) >= 60, "the card's check section lost its figures"
    assert any(k.endswith("dsmnet/E_R_deg_median") for k in recorded)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rerun = model_card.subset_figures()
    finally:
        torch.set_num_threads(threads)
    problems = model_card.compare(recorded, rerun)
    assert not problems, ("the model card no longer matches a rerun (python -m dsmnet_ros.tools.model_card "
                          "--write regenerates it):\n" + "\n".join(problems[:20]))


def test_compare_reports_a_changed_figure():
    recorded = {"registration/small/dsmnet/E_R_deg_median": 1.0, "sampling/dsmnet/fscore": 0.5}
    assert model_card.compare(recorded, dict(recorded)) == []
    moved = dict(recorded, **{"sampling/dsmnet/fscore": 0.5 + 2e-6})
    assert model_card.compare(recorded, moved) == ["sampling/dsmnet/fscore: card 0.5, rerun 0.500002"]
    assert model_card.compare(recorded, {"sampling/dsmnet/fscore": 0.5}) == [
        "registration/small/dsmnet/E_R_deg_median: in the card, not in the rerun"]


@pytest.mark.parametrize("name", [name for name, _ in model_card.FULL_RUNS])
def test_the_cards_tables_are_those_of_the_committed_json(name):
    section = read_section(model_card.CARD, model_card.SECTION)
    assert section is not None
    results = json.loads((model_card.CARD.parent / f"{name}.json").read_text())
    tables = [registration_table(summary) for summary in results["registration"].values()]
    if results.get("sampling"):
        tables.append(sampling_table(results["sampling"]))
    if results.get("windows"):
        tables.append(windows_table(results["windows"]))
    assert tables
    for table in tables:
        assert table in section, f"docs/MODEL.md does not carry the table of docs/{name}.json"


def test_the_card_records_commit_and_machine_and_claims_no_exact_reproduction():
    text = model_card.CARD.read_text()
    section = read_section(model_card.CARD, model_card.SECTION)
    assert section is not None and "Produced at commit `" in section and "CPUs" in section
    assert "last digit" not in text
