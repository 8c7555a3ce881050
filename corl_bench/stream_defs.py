"""The named streams as plain data (task names, quality, setting, description), with no imports
of the package: `corl_bench.streams` builds streams from it, and the dataset cards name the streams
that use each dataset without importing the stream machinery (which loads datasets)."""

from __future__ import annotations

from collections.abc import Sequence

SETTINGS = ("TICORL", "DICORL", "CICORL", "mixed")

CW10 = ("hammer", "push-wall", "faucet-close", "push-back", "stick-pull", "handle-press-side", "push",
        "shelf-place", "window-close", "peg-unplug-side")
CW10_ORD2 = ("handle-press-side", "faucet-close", "shelf-place", "stick-pull", "peg-unplug-side", "hammer",
             "push-back", "push-wall", "push", "window-close")
CW10_ORD3 = ("stick-pull", "push-wall", "shelf-place", "window-close", "hammer", "peg-unplug-side",
             "push-back", "faucet-close", "push", "handle-press-side")


def _v3(names: Sequence[str]) -> tuple[str, ...]:
    return tuple(f"{n}-v3" for n in names)


# name -> (tasks, quality, setting, description)
NAMED_STREAMS: dict[str, tuple[tuple[str, ...], str, str, str]] = {
    "cw10": (_v3(CW10), "expert", "mixed", "Continual World 10 (Wolczyk et al.), expert data"),
    "cw20": (_v3(CW10 + CW10), "expert", "mixed", "CW10 twice"),
    "cw10-ord2": (_v3(CW10_ORD2), "expert", "mixed", "Continual World's second task order"),
    "cw10-ord3": (_v3(CW10_ORD3), "expert", "mixed", "Continual World's third task order"),
    "cw4": (_v3(CW10[:4]), "medium", "mixed", "first four CW10 tasks, medium (mixed-quality) data"),
    "ant-dir-4": (("ant-dir-10", "ant-dir-15", "ant-dir-19", "ant-dir-25"), "expert", "CICORL",
                  "Ant-dir goals 10, 15, 19, 25 (311.1, 215.1, 202.1, 19.9 degrees)"),
    "cheetah-dir-2": (("cheetah-dir-forward", "cheetah-dir-backward"), "expert", "CICORL",
                      "HalfCheetah forward then backward"),
    "ticorl-push": (_v3(("push", "push-wall", "push-back")), "expert", "TICORL",
                    "one purpose (push) in three environments"),
    "dicorl-4": (_v3(("push", "stick-pull", "faucet-close", "handle-press-side")), "expert", "DICORL",
                 "four purposes: push, pull, turn, press"),
    "cicorl-cheetah": (("cheetah-dir-forward", "cheetah-dir-backward"), "expert", "CICORL",
                       "one environment, two goals (alias of cheetah-dir-2)"),
    "quickstart": (_v3(("push", "window-close")), "expert", "DICORL",
                   "two short tasks for the README quick start"),
}


def pass_starts(tasks: Sequence[str]) -> tuple[int, ...]:
    """Where a stream that is one sequence of tasks run several times over (CW20 = CW10 twice)
    begins each pass after the first: (10,) for cw20, () for a stream that does not repeat itself
    whole. t-DGR's forward transfer restarts its start value at these positions."""
    n = len(tasks)
    for period in range(1, n):
        if n % period == 0 and tuple(tasks) == tuple(tasks[:period]) * (n // period):
            return tuple(range(period, n, period))
    return ()


STREAMS_TABLE_BEGIN = "<!-- generated: corl_bench.stream_defs.streams_markdown() -->"
STREAMS_TABLE_END = "<!-- /generated -->"


def streams_markdown() -> str:
    """The named streams as the markdown table of docs/streams.md (a test keeps that page equal to
    it; print it with `python -m corl_bench.stream_defs`)."""
    lines = ["| name | tasks | quality | setting | what |", "| --- | --- | --- | --- | --- |"]
    for name, (tasks, quality, setting, desc) in NAMED_STREAMS.items():
        short = [t.removesuffix("-v3") for t in tasks]
        shown = ", ".join(short) + (" (v3)" if all(t.endswith("-v3") for t in tasks) else "")
        lines.append(f"| `{name}` | {len(tasks)}: {shown} | {quality} | {setting} | {desc} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(streams_markdown(), end="")
