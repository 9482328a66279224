"""``farside graph``: the services of both sites and the keys between them, from
``common.wiring``, as text, as a Mermaid flowchart, or as common/README.md's key table."""

from __future__ import annotations

import re

from common import wiring

FORMATS = ("text", "mermaid", "table")
TABLE_BEGIN = "<!-- key table: made by `farside graph --format table`; tests/unit/test_wiring.py checks it -->"
TABLE_END = "<!-- end of key table -->"


def render(fmt: str) -> str:
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, not {fmt!r}")
    return {"text": text, "mermaid": mermaid, "table": table}[fmt]()


def text() -> str:
    """Per key: what it carries, who sends it and who takes it."""
    lines = []
    for site in wiring.SITES_IN_ORDER:
        lines.append(f"{site} site:")
        lines += [f"  {s.name:<14} {s.does}" for s in wiring.SERVICES if s.site == site]
    lines.append("")
    lines.append("keys (farside/<robot>/...):")
    for key in wiring.KEYS:
        arrow = "ask" if key.kind == "request" else "->"
        lines.append(f"  {key.template}  [{key.message}, {key.kind}, {_qos(key)}]")
        lines.append(
            f"      {', '.join(wiring.producers(key)) or '(none)'} {arrow} {', '.join(wiring.consumers(key)) or '(none)'}"
        )
    return "\n".join(lines) + "\n"


def mermaid() -> str:
    """A flowchart: one box per service, grouped by site; one edge per key and pair."""
    out = ["flowchart LR"]
    for site in wiring.SITES_IN_ORDER:
        out.append(f"  subgraph {site}[{site} site]")
        out += [f"    {_node_id(s.site, s.name)}[{s.name}]" for s in wiring.SERVICES if s.site == site]
        out.append("  end")
    for key in wiring.KEYS:
        if key.kind == "token" or key.template.startswith("health/"):
            continue  # every service has both: edges from all of them would hide the rest
        for source in wiring.producers(key):
            for target in wiring.consumers(key):
                a, b = source, target
                style = "-.->" if key.kind == "request" else "-->"
                out.append(f'  {_node_id(*a.split("/"))} {style}|"{key.template}"| {_node_id(*b.split("/"))}')
    return "\n".join(out) + "\n"


def table() -> str:
    """common/README.md's key table (between its markers)."""
    rows = [
        "| Key | Message | Kind, QoS | From | To | Notes |",
        "|---|---|---|---|---|---|",
    ]
    for key in wiring.KEYS:
        message = key.message if key.kind == "token" else f"`{key.message}`"
        if key.kind == "request":
            message += " → `Reply`"
        rows.append(
            f"| `farside/<robot>/{_placeholders(key.template)}` | {message} | {key.kind}, {_qos(key)} "
            f"| {_names(wiring.producers(key))} | {_names(wiring.consumers(key))} | {key.note} |"
        )
    return "\n".join([TABLE_BEGIN, *rows, TABLE_END]) + "\n"


def table_in(readme_text: str) -> str:
    """The key table as written in a README (markers included), or '' if it has none."""
    start, end = readme_text.find(TABLE_BEGIN), readme_text.find(TABLE_END)
    return "" if start < 0 or end < 0 else readme_text[start : end + len(TABLE_END)] + "\n"


def _qos(key: wiring.Key) -> str:
    q = key.qos
    words = [q.priority.lower()] + (["express"] if q.express else []) + ([] if q.drop else ["block"])
    return " ".join(words)


def _names(services: list[str]) -> str:
    return ", ".join(services) if services else "—"


def _placeholders(template: str) -> str:
    return re.sub(r"\{([a-z]+)\}", r"<\1>", template).replace("<camera>", "<cam>")


def _node_id(site: str, name: str) -> str:
    return f"{site}_{name}".replace("*", "any").replace("-", "_") if name != "every service" else "every"
