"""docs/protocol.md agrees with rig.dbc (the DBC is the source of truth)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from guidectl.protocol import get_codec

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
CODEC = get_codec()


def rows(text: str) -> list[list[str]]:
    return [
        [cell.strip() for cell in line.strip().strip("|").split("|")]
        for line in text.splitlines()
        if line.startswith("| `")
    ]


def section(text: str, name: str) -> str:
    match = re.search(rf"^### {name} — (.*?)(?=^#)", text, re.S | re.M)
    assert match, f"no section for {name}"
    return match.group(0)


def number(cell: str) -> float:
    return float(cell.replace("−", "-"))


@pytest.fixture(scope="module")
def doc() -> str:
    return DOC.read_text(encoding="utf-8")


def test_message_table(doc):
    table = {r[0].strip("`"): r for r in rows(doc.split("## Messages", 1)[1].split("###")[0])}
    assert set(table) == set(CODEC.names)
    for info in CODEC.messages:
        _, frame_id, direction, cycle, dlc, purpose = table[info.name]
        assert purpose == info.comment
        assert int(frame_id, 16) == info.frame_id
        assert direction == f"{info.senders[0]} → {', '.join(info.receivers)}"
        assert int(dlc) == info.length
        if info.cycle_time_s is None:
            assert cycle == "event"
        else:
            assert cycle.startswith(f"{info.cycle_time_s * 1000:g} ms")
            assert cycle.endswith("+ event") == (info.send_type == "CyclicAndEvent")


@pytest.mark.parametrize("name", CODEC.names)
def test_signal_tables(doc, name):
    info = CODEC.info(name)
    message = CODEC.database.get_message_by_name(name)
    table = {r[0].split("`")[1]: r for r in rows(section(doc, name))}
    assert set(table) == {s.name for s in info.signals}
    for sig, cantools_sig in zip(info.signals, message.signals, strict=True):
        _, bits, typ, unit, scale, rng, values, meaning = table[sig.name]
        first, last = (int(b) for b in bits.split("–"))
        assert (first, last - first + 1) == (cantools_sig.start, sig.length)
        assert typ == ("int" if sig.is_signed else "uint") + str(sig.length)
        assert unit == sig.unit
        assert number(scale) == pytest.approx(sig.scale)
        low, high = (number(x) for x in rng.split("…"))
        assert (low, high) == (pytest.approx(sig.minimum), pytest.approx(sig.maximum))
        expected_values = ", ".join(f"{k} {v}" for k, v in (sig.choices or {}).items())
        assert values == expected_values
        assert meaning == sig.comment


def _fmt(x: float) -> str:
    return f"{int(x)}" if float(x).is_integer() else f"{x:g}"


def generated_tables() -> str:
    """The '## Messages' block of docs/protocol.md, generated from rig.dbc. After
    editing the DBC, paste this output into the doc (the failure message shows it)."""
    out = ["| Message | ID | Direction | Cycle | DLC | Purpose |", "|---|---|---|---|---|---|"]
    for m in CODEC.messages:
        cycle = f"{m.cycle_time_s * 1000:g} ms" if m.cycle_time_s else "event"
        if m.send_type == "CyclicAndEvent":
            cycle += " + event"
        out.append(
            f"| `{m.name}` | 0x{m.frame_id:08X} | {m.senders[0]} → "
            f"{', '.join(m.receivers)} | {cycle} | {m.length} | {m.comment} |"
        )
    out.append("")
    for m in CODEC.messages:
        out += [
            f"### {m.name} — 0x{m.frame_id:08X}, {m.senders[0]} → {', '.join(m.receivers)}",
            "",
            "| Signal | Bits | Type | Unit | Scale | Range | Values | Meaning |",
            "|---|---|---|---|---|---|---|---|",
        ]
        message = CODEC.database.get_message_by_name(m.name)
        for s, cs in zip(m.signals, message.signals, strict=True):
            kind = ("int" if s.is_signed else "uint") + str(s.length)
            values = ", ".join(f"{k} {v}" for k, v in s.choices.items()) if s.choices else ""
            note = " (multiplexer)" if s.is_multiplexer else ""
            if s.multiplexer_ids:
                note = f" (when FrequencyRef = {s.multiplexer_ids[0]})"
            out.append(
                f"| `{s.name}`{note} | {cs.start}–{cs.start + s.length - 1} | {kind} | "
                f"{s.unit} | {_fmt(s.scale)} | {_fmt(s.minimum)} … {_fmt(s.maximum)} | "
                f"{values} | {s.comment} |"
            )
        out.append("")
    return "\n".join(out) + "\n"


def test_message_block_is_exactly_the_generated_one(doc):
    block = doc.split("## Messages\n\n", 1)[1].split("## Timing", 1)[0]
    expected = generated_tables()
    assert block == expected, "regenerate the tables:\n" + expected
