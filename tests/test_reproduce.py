"""`corl-data reproduce`: a card's recorded command re-collects its dataset's bytes, a changed
setting is caught with the first differing array and episode, and every committed card records a
command that corl-collect accepts as it stands."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest

from corl_bench.collect import collect_dataset
from corl_bench.collect.cli import build_parser as collect_parser
from corl_bench.data.cards import read_manifest, write_cards
from corl_bench.data_cli import main as data_main

REPO = Path(__file__).resolve().parents[1]
CARDS = REPO / "data_cards"


@pytest.fixture(scope="module")
def carded(tmp_path_factory):
    """A small real dataset in a cache root and its card."""
    root = tmp_path_factory.mktemp("datasets")
    path = collect_dataset("reach-v3", "expert", episodes=3, root=root, progress=False)
    cards = tmp_path_factory.mktemp("cards")
    write_cards([path], cards)
    return root, cards


def test_reproduce_matches_the_card(carded, capsys):
    root, cards = carded
    assert data_main(["reproduce", "reach-v3", "expert", "--cards", str(cards), "--root", str(root)]) == 0
    out = capsys.readouterr().out
    sha = read_manifest(cards / "manifest.json")["datasets"]["reach-v3/expert"]["sha256"]
    assert f"card      sha256 {sha}" in out and f"collected sha256 {sha}" in out
    assert "match: reach-v3/expert re-collects to its card's bytes" in out


def test_reproduce_names_the_first_difference(carded, tmp_path, capsys):
    root, cards = carded
    edited = tmp_path / "cards"
    edited.mkdir()
    manifest = json.loads((cards / "manifest.json").read_text())
    entry = manifest["datasets"]["reach-v3/expert"]
    entry["command"] = entry["command"].replace("--seed 0", "--seed 1")  # a card whose command lost a setting
    (edited / "manifest.json").write_text(json.dumps(manifest))
    assert data_main(["reproduce", "reach-v3", "expert", "--cards", str(edited), "--root", str(root)]) == 1
    err = capsys.readouterr().err
    assert "MISMATCH: reach-v3/expert" in err
    assert "first differs at episode 0" in err  # other seeds: other goals from the first episode on


def test_reproduce_refuses_unknown_cards_with_suggestions(carded, tmp_path, capsys):
    root, cards = carded
    assert data_main(["reproduce", "reach-v3", "medium", "--cards", str(cards), "--root", str(root)]) == 2
    assert "no card for reach-v3/medium" in capsys.readouterr().err
    assert data_main(["reproduce", "reach-v3", "expert", "--cards", str(tmp_path / "none")]) == 2
    assert "give the cards directory with --cards" in capsys.readouterr().err


def test_reproduce_refuses_a_command_corl_collect_does_not_accept(carded, tmp_path, capsys):
    root, cards = carded
    edited = tmp_path / "cards"
    edited.mkdir()
    manifest = json.loads((cards / "manifest.json").read_text())
    manifest["datasets"]["reach-v3/expert"]["command"] += " --bogus-flag 1"
    (edited / "manifest.json").write_text(json.dumps(manifest))
    assert data_main(["reproduce", "reach-v3", "expert", "--cards", str(edited), "--root", str(root)]) == 2
    err = capsys.readouterr().err
    assert "corl-collect does not accept the card's command" in err and "--bogus-flag" in err


def test_first_difference_sees_bytes_as_the_checksum_does(carded):
    """-0.0 and 0.0 hash differently and are named; a NaN equal to itself is not a difference."""
    import numpy as np

    from corl_bench.data.cache import dataset_path
    from corl_bench.data.format import first_difference, read_dataset

    root, _ = carded
    a = read_dataset(dataset_path("reach-v3", "expert", root))
    b = read_dataset(dataset_path("reach-v3", "expert", root))
    assert first_difference(a, b) is None
    a.rewards[0], b.rewards[0] = np.nan, np.nan
    assert first_difference(a, b) is None
    a.rewards[5], b.rewards[5] = 0.0, -0.0
    assert first_difference(a, b) == "rewards first differs at episode 0, step 5 (row 5; 1 of 600 rows differ)"


def _committed_entries(cards: Path = CARDS):
    return read_manifest(cards / "manifest.json")["datasets"] if (cards / "manifest.json").exists() else {}


@pytest.mark.parametrize("cards,key", [(c, k) for c in (CARDS, CARDS / "paper") for k in sorted(_committed_entries(c))])
def test_every_committed_card_records_a_complete_command(cards, key):
    """The recorded command parses as it stands (no flag corl-collect lacks) and names everything
    that decides the bytes: task, quality, episodes, policy, seed, and the medium calibration or
    the SAC budget; re-collection needs nothing else. Both data versions' cards."""
    e = _committed_entries(cards)[key]
    argv = shlex.split(e["command"])
    assert argv[0] == "corl-collect"
    args = collect_parser().parse_args(argv[1:])  # exits on an unknown flag
    assert args.env == [e["task"]] and args.quality == e["quality"] and args.episodes == e["episodes"]
    assert args.policy == e["policy"] and "--seed" in argv
    if e["policy"] == "scripted" and e["quality"] == "medium":
        assert "--calibration-episodes" in argv or "--strength" in argv
    if e["policy"] == "sac" and args.sac_actors:  # rolled out from committed actors: the file is all it needs
        assert (REPO / args.sac_actors).is_file() and not Path(args.sac_actors).is_absolute()
    elif e["policy"] == "sac":
        assert "--sac-steps" in argv and "--sac-hp" in argv
    assert len(e["sha256"]) == 64


def test_a_card_rolled_out_from_committed_actors_reproduces_without_training(tmp_path, capsys):
    """A card whose command names `--sac-actors` (the Ant-dir cards) re-collects from that file: the
    note says so, nothing is trained, and the bytes match."""
    from corl_bench.collect.cli import main as collect_main

    actors = "data_cards/ant-dir-4/expert_actors.pt"
    if not (REPO / actors).is_file():
        pytest.skip("no committed actors for ant-dir-4")
    root, cards = tmp_path / "datasets", tmp_path / "cards"
    argv = ["--env", "ant-dir-4", "--quality", "expert", "--episodes", "2", "--policy", "sac", "--seed", "0",
            "--sac-actors", str(REPO / actors), "--out", str(root), "--no-progress"]
    assert collect_main(argv) in (0, None)
    write_cards([root / "ant-dir-4" / "expert.hdf5"], cards)
    assert data_main(["reproduce", "ant-dir-4", "expert", "--cards", str(cards), "--root", str(root)]) == 0
    out = capsys.readouterr().out
    assert "(no training)" in out and "the command trains it" not in out
    assert "match: ant-dir-4/expert re-collects to its card's bytes" in out


@pytest.mark.parametrize("task", ["push-wall-v3", "window-close-v3"])
def test_committed_expert_cards_recollect_to_their_sha256(task, capsys):
    """Two committed cards re-collected from scratch on this machine (50 scripted episodes each)."""
    if f"{task}/expert" not in _committed_entries():
        pytest.skip(f"no committed card for {task}/expert")
    assert data_main(["reproduce", task, "expert", "--cards", str(CARDS)]) == 0, capsys.readouterr()


def test_the_default_medium_command_makes_the_committed_card(tmp_path):
    """`corl-collect --env hammer-v3 --quality medium --episodes 50`, without any calibration flag,
    gives the committed card's bytes: the default calibration is the one the cards used."""
    from corl_bench.collect.cli import main as collect_main
    from corl_bench.data.format import read_dataset

    e = _committed_entries().get("hammer-v3/medium")
    if e is None:
        pytest.skip("no committed card for hammer-v3/medium")
    assert collect_main(["--env", "hammer-v3", "--quality", "medium", "--episodes", "50", "--out", str(tmp_path),
                         "--no-progress"]) in (0, None)
    ds = read_dataset(tmp_path / "hammer-v3" / "medium.hdf5")
    assert ds.metadata["sha256"] == e["sha256"]
    assert "--calibration-episodes 30" in ds.metadata["command"]
