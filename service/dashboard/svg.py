"""Small inline SVG pictures drawn on the server (no script, no library): a model's lineage as a graph, and a
verdict's interval against its equivalence band.

Both are plain markup with ``role="img"`` and a ``<title>``/``<desc>`` naming what they show, so a screen reader
reads the same facts the table beside each picture gives.
"""

from __future__ import annotations

from collections.abc import Sequence
from html import escape
from typing import Any

from markupsafe import Markup

__all__ = ["interval_svg", "lineage_svg"]

_NODE_W, _NODE_H, _GAP_X, _ROW_H, _PAD = 150, 46, 40, 70, 12


def lineage_svg(versions: Sequence[Any], aliases: Sequence[Any]) -> Markup:
    """A model's versions as boxes, each below its parent (children of one parent side by side), arrows from
    parent to child; a version's method, its status (purged, held, discarded) and its aliases in its box."""
    if not versions:
        return Markup("")
    by_id = {v.id: v for v in versions}
    children: dict[str | None, list[Any]] = {}
    for v in sorted(versions, key=lambda v: v.version):
        parent = v.parent_version_id if v.parent_version_id in by_id else None
        children.setdefault(parent, []).append(v)
    alias_of: dict[str, list[str]] = {}
    for a in aliases:
        alias_of.setdefault(a.model_version_id, []).append(a.alias)
    place: dict[str, tuple[int, int]] = {}
    next_col = 0

    def lay(v: Any, depth: int) -> int:
        nonlocal next_col
        kids = children.get(v.id, [])
        if not kids:
            col = next_col
            next_col += 1
        else:
            cols = [lay(k, depth + 1) for k in kids]
            col = cols[0]
        place[v.id] = (col, depth)
        return col

    for root in children.get(None, []):
        lay(root, 0)
    width = _PAD * 2 + max(1, next_col) * (_NODE_W + _GAP_X) - _GAP_X
    height = _PAD * 2 + (max(d for _, d in place.values()) + 1) * _ROW_H - (_ROW_H - _NODE_H)
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" class="lineage" role="img" aria-labelledby="lineage-title '
             f'lineage-desc" viewBox="0 0 {width} {height}" width="{width}" height="{height}">',
             '<title id="lineage-title">Lineage of the model\'s versions</title>',
             '<desc id="lineage-desc">' + escape("; ".join(
                 f"v{v.version} ({v.method})" + (f" from v{by_id[v.parent_version_id].version}"
                                                 if v.parent_version_id in by_id else "") for v in versions))
             + "</desc>",
             '<defs><marker id="arrow" viewBox="0 0 10 10" refX="10" refY="5" markerWidth="7" markerHeight="7" '
             'orient="auto-start-reverse"><path d="M0,0 L10,5 L0,10 z" class="edge-head"/></marker></defs>']

    def xy(vid: str) -> tuple[int, int]:
        col, depth = place[vid]
        return _PAD + col * (_NODE_W + _GAP_X), _PAD + depth * _ROW_H

    for v in versions:
        if v.parent_version_id in place and v.id in place:
            px, py = xy(v.parent_version_id)
            cx, cy = xy(v.id)
            parts.append(f'<line class="edge" x1="{px + _NODE_W // 2}" y1="{py + _NODE_H}" x2="{cx + _NODE_W // 2}" '
                         f'y2="{cy}" marker-end="url(#arrow)"/>')
    for v in versions:
        if v.id not in place:
            continue
        x, y = xy(v.id)
        state = "purged" if v.purged else (v.status or "ready")
        names = alias_of.get(v.id, [])
        parts.append(f'<g class="node node-{escape(state)}"><rect x="{x}" y="{y}" width="{_NODE_W}" '
                     f'height="{_NODE_H}" rx="6"/>'
                     f'<text x="{x + 8}" y="{y + 18}" class="node-title">v{v.version} · {escape(v.method[:14])}</text>'
                     f'<text x="{x + 8}" y="{y + 36}" class="node-sub">{escape(state)}'
                     + (escape(" · " + ", ".join(names)) if names else "") + "</text></g>")
    parts.append("</svg>")
    return Markup("".join(parts))


def interval_svg(low: float, high: float, auc: float, margin: float) -> Markup:
    """The AUC scale 0…1 with the equivalence band 0.5 ± δ shaded, the TOST interval [L, U] as a bar and the
    estimate as a dot: forgotten when the bar lies inside the band."""
    w, h, pad = 360, 64, 16

    def x(v: float) -> float:
        return pad + max(0.0, min(1.0, v)) * (w - 2 * pad)

    ticks = "".join(f'<line class="tick" x1="{x(t):.1f}" y1="40" x2="{x(t):.1f}" y2="46"/>'
                    f'<text class="tick-label" x="{x(t):.1f}" y="58" text-anchor="middle">{t:g}</text>'
                    for t in (0.0, 0.25, 0.5, 0.75, 1.0))
    desc = (f"AUC {auc:.3f}, interval [{low:.3f}, {high:.3f}], equivalence band [{0.5 - margin:.2f}, "
            f"{0.5 + margin:.2f}]")
    return Markup(
        f'<svg xmlns="http://www.w3.org/2000/svg" class="interval" role="img" viewBox="0 0 {w} {h}" width="{w}" '
        f'height="{h}"><title>Membership verdict interval</title><desc>{escape(desc)}</desc>'
        f'<rect class="band" x="{x(0.5 - margin):.1f}" y="8" width="{x(0.5 + margin) - x(0.5 - margin):.1f}" '
        f'height="30"><title>equivalence band</title></rect>'
        f'<line class="axis" x1="{pad}" y1="40" x2="{w - pad}" y2="40"/>{ticks}'
        f'<line class="ci" x1="{x(low):.1f}" y1="23" x2="{x(high):.1f}" y2="23"/>'
        f'<line class="ci-end" x1="{x(low):.1f}" y1="16" x2="{x(low):.1f}" y2="30"/>'
        f'<line class="ci-end" x1="{x(high):.1f}" y1="16" x2="{x(high):.1f}" y2="30"/>'
        f'<circle class="estimate" cx="{x(auc):.1f}" cy="23" r="5"/></svg>')
