"""Tables the docs show that are derived from code or data cannot go stale: each is regenerated
here and compared with what is committed (a new stream, task or card fails this test until the
page is regenerated, with the command in the message)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from corl_bench.data.cards import read_manifest, write_summary
from corl_bench.stream_defs import STREAMS_TABLE_BEGIN, STREAMS_TABLE_END, streams_markdown

ROOT = Path(__file__).resolve().parents[1]


def test_the_streams_table_of_the_docs_is_the_registry():
    text = (ROOT / "docs" / "streams.md").read_text()
    assert STREAMS_TABLE_BEGIN in text, "docs/streams.md lost its generated streams table"
    block = text.split(STREAMS_TABLE_BEGIN + "\n", 1)[1].split(STREAMS_TABLE_END, 1)[0]
    assert block == streams_markdown(), ("docs/streams.md's streams table is stale: replace it with the output of "
                                         "python -m corl_bench.stream_defs")


@pytest.mark.parametrize("cards", ["data_cards", "data_cards/paper"])
def test_the_cards_summary_is_what_its_manifest_makes(cards, tmp_path):
    """data_cards/README.md (and the paper version's) list every dataset with the streams that use
    it: regenerated from the committed manifest, they must equal the committed files."""
    src = ROOT / cards
    if (src / "scripted_success.json").exists():
        shutil.copyfile(src / "scripted_success.json", tmp_path / "scripted_success.json")
    made = write_summary(read_manifest(src / "manifest.json")["datasets"], tmp_path)
    assert made.read_text() == (src / "README.md").read_text(), (
        f"{cards}/README.md is stale: corl-data card --all --root <its datasets> --out {cards} (or regenerate "
        "it from its manifest with corl_bench.data.cards.write_summary)")
