"""Small server-rendered SVG charts (scatter and line, linear or log axes): no JavaScript, no CDN."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from html import escape

PALETTE = ("#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e", "#e6ab02", "#a6761d", "#666666",
           "#1f78b4", "#b2df8a")


@dataclass
class Series:
    """Points (x, y) of one method; ``line`` joins them in x order; ``marks`` are extra labelled points."""
    name: str
    points: list[tuple[float, float]]
    line: bool = False
    colour: str = ""
    marks: list[tuple[float, float, str]] = field(default_factory=list)


def _scale(lo: float, hi: float, log: bool):
    if log:
        lo, hi = math.log10(lo), math.log10(hi)
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    pad = 0.06 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    return (lambda v: ((math.log10(v) if log else v) - lo) / (hi - lo)), lo, hi


def _ticks(lo: float, hi: float, log: bool) -> list[float]:
    if log:
        return [10.0 ** k for k in range(math.floor(lo), math.ceil(hi) + 1) if lo <= k <= hi] or [10.0 ** lo]
    step = 10 ** math.floor(math.log10((hi - lo) / 4)) if hi > lo else 1.0
    for m in (1, 2, 5, 10):
        if (hi - lo) / (step * m) <= 6:
            step *= m
            break
    return [k * step for k in range(math.ceil(lo / step), math.floor(hi / step) + 1)]


def chart(series: list[Series], xlabel: str, ylabel: str, xlog: bool = False, ylog: bool = False,
          width: int = 560, height: int = 360, title: str = "", css_class: str = "chart") -> str:
    """An SVG chart; non-finite or (on log axes) non-positive values are left out."""
    def ok(x, y):
        return (math.isfinite(x) and math.isfinite(y) and (x > 0 or not xlog) and (y > 0 or not ylog))

    pts = [(x, y) for s in series for x, y in s.points + [(a, b) for a, b, _ in s.marks] if ok(x, y)]
    if not pts:
        return f"<p class='{css_class}-empty'>No data to chart yet.</p>"
    left, right, top, bottom = 62, 150, 24, 46
    w, h = width - left - right, height - top - bottom
    fx, xlo, xhi = _scale(min(p[0] for p in pts), max(p[0] for p in pts), xlog)
    fy, ylo, yhi = _scale(min(p[1] for p in pts), max(p[1] for p in pts), ylog)

    def X(v):
        return left + fx(v) * w

    def Y(v):
        return top + (1 - fy(v)) * h

    out = [f"<svg class='{css_class}' xmlns='http://www.w3.org/2000/svg' width='{width}' height='{height}' "
           f"viewBox='0 0 {width} {height}' role='img' aria-label='{escape(title or ylabel)}'>",
           f"<rect x='{left}' y='{top}' width='{w}' height='{h}' fill='none' stroke='#999'/>"]
    for t in _ticks(xlo, xhi, xlog):
        out.append(f"<line x1='{X(t):.1f}' x2='{X(t):.1f}' y1='{top + h}' y2='{top + h + 4}' stroke='#999'/>"
                   f"<text x='{X(t):.1f}' y='{top + h + 16}' font-size='10' text-anchor='middle'>{t:g}</text>")
    for t in _ticks(ylo, yhi, ylog):
        out.append(f"<line x1='{left - 4}' x2='{left}' y1='{Y(t):.1f}' y2='{Y(t):.1f}' stroke='#999'/>"
                   f"<text x='{left - 6}' y='{Y(t) + 3:.1f}' font-size='10' text-anchor='end'>{t:g}</text>")
    out.append(f"<text x='{left + w / 2}' y='{height - 8}' font-size='11' text-anchor='middle'>{escape(xlabel)}</text>"
               f"<text x='14' y='{top + h / 2}' font-size='11' text-anchor='middle' "
               f"transform='rotate(-90 14 {top + h / 2})'>{escape(ylabel)}</text>")
    for i, s in enumerate(series):
        colour = s.colour or PALETTE[i % len(PALETTE)]
        good = sorted((p for p in s.points if ok(*p)), key=lambda p: p[0])
        if s.line and len(good) > 1:
            path = " ".join(f"{X(x):.1f},{Y(y):.1f}" for x, y in good)
            out.append(f"<polyline class='series-line' points='{path}' fill='none' stroke='{colour}' "
                       f"stroke-width='1.5'/>")
        for x, y in good:
            out.append(f"<circle class='point' data-series='{escape(s.name)}' cx='{X(x):.1f}' cy='{Y(y):.1f}' r='4' "
                       f"fill='{colour}'><title>{escape(s.name)}: {x:.3g}, {y:.3g}</title></circle>")
        for x, y, label in s.marks:
            if ok(x, y):
                out.append(f"<text class='mark' x='{X(x):.1f}' y='{Y(y) + 4:.1f}' font-size='14' fill='{colour}' "
                           f"text-anchor='middle'>×<title>{escape(s.name)}: {escape(label)}</title></text>")
        ly = top + 12 + 14 * i
        out.append(f"<rect x='{left + w + 10}' y='{ly - 8}' width='10' height='10' fill='{colour}'/>"
                   f"<text x='{left + w + 24}' y='{ly + 1}' font-size='10'>{escape(s.name[:22])}</text>")
    out.append("</svg>")
    return "".join(out)


def pareto_front(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Points not dominated in (smaller x, smaller y): the speed-against-accuracy frontier, in x order."""
    front, best = [], math.inf
    for x, y in sorted(points):
        if y < best:
            front.append((x, y))
            best = y
    return front
