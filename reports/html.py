"""The report's text: numbers as text, and the one self-contained HTML page.

The page is built from a small document model (:class:`Section` holding
:class:`Paragraph`, :class:`Table`, :class:`Items` and :class:`FigureBlock`
blocks). Every piece of text is escaped here, figures are embedded as
base64 PNG ``data:`` URIs, the CSS is inline, and there is no JavaScript.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import math

MISSING = "n/a"  # text of a value that is absent or not finite
PLAIN_EXPONENTS = range(-3, 6)  # decimal exponents written without scientific notation


# --- numbers as text -----------------------------------------------------------------------------

def is_finite(value) -> bool:
    """True for a finite real number (not None, a bool, NaN or an infinity)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def error_digits(error: float) -> int:
    """Significant digits to quote an uncertainty with (the Particle Data Group's rule).

    The three leading digits of the error decide: 100-354 -> 2 digits, 355-949 -> 1 digit,
    950-999 -> rounded up to 1000, quoted with 2 digits.

    >>> error_digits(0.0665), error_digits(0.0123)
    (1, 2)
    """
    exponent = math.floor(math.log10(error))
    leading = int(round(error / 10.0 ** (exponent - 2)))
    return 1 if 355 <= leading <= 949 else 2


def format_measurement(value, error, unit: str = "") -> str:
    """``value ± error`` with the digits the error supports, e.g. ``100.12 ± 0.07``.

    The error is rounded to 1 or 2 significant digits (:func:`error_digits`) and the value to the
    same decimal place; values outside 1e-3 .. 1e6 share a power of ten: ``(2.500 ± 0.012)e-05``.
    A missing or non-finite error gives the value to 6 significant digits and ``± n/a``.

    >>> format_measurement(100.1234, 0.0665)
    '100.12 ± 0.07'
    >>> format_measurement(2.5e-5, 1.23e-7, "m")
    '(2.500 ± 0.012)e-05 m'
    """
    suffix = f" {unit}" if unit else ""
    if not is_finite(value):
        return MISSING
    if not is_finite(error) or error <= 0:
        tail = "± 0" if is_finite(error) and error == 0 else f"± {MISSING}"
        return f"{value:.6g} {tail}{suffix}"
    digits = error_digits(error)
    error_exponent = math.floor(math.log10(error))
    last_place = error_exponent - digits + 1  # decimal exponent of the last quoted digit
    if round(error, -last_place) >= 10.0 ** (error_exponent + 1):  # 0.0996 -> 0.10, not 0.100
        last_place += 1
    value_exponent = math.floor(math.log10(abs(value))) if value != 0 else error_exponent
    leading_exponent = max(value_exponent, error_exponent)
    scale_exponent = 0 if leading_exponent in PLAIN_EXPONENTS else leading_exponent
    place = last_place - scale_exponent
    decimals = max(-place, 0)
    scaled_value = round(value / 10.0 ** scale_exponent, -place)
    scaled_error = round(error / 10.0 ** scale_exponent, -place)
    if scaled_value == 0:
        scaled_value = 0.0  # no "-0.00"
    text = f"{scaled_value:.{decimals}f} ± {scaled_error:.{decimals}f}"
    if scale_exponent == 0:
        return text + suffix
    return f"({text})e{scale_exponent:+03d}{suffix}"


UNIT_POWERS = {"^-1": "⁻¹", "^-2": "⁻²", "^2": "²", "^3": "³"}


def unit_text(unit: str) -> str:
    """A unit as displayed: powers as superscripts, e.g. ``W/(m^2 sr)`` -> ``W/(m² sr)``.

    >>> unit_text("W/m^2")
    'W/m²'
    """
    for plain, superscript in UNIT_POWERS.items():
        unit = unit.replace(plain, superscript)
    return unit


def format_number(value, digits: int = 6) -> str:
    """A number to ``digits`` significant digits (``n/a`` where absent or not finite)."""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    return f"{value:.{digits}g}" if is_finite(value) else MISSING


def format_pull(value) -> str:
    """A pull (value - true) / standard error [1], signed, 2 decimals."""
    return f"{value:+.2f}" if is_finite(value) else MISSING


# --- the document model --------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Cell:
    """One table cell: its text, and optional CSS class and inline style (e.g. a background colour)."""

    text: str
    css_class: str = ""
    style: str = ""


@dataclasses.dataclass(frozen=True)
class Table:
    """A table with an ``id``: a caption, a header row, body rows (str or :class:`Cell` each) and an
    optional CSS class per row (e.g. ``"chosen"``)."""

    id: str
    caption: str
    header: tuple
    rows: tuple
    row_classes: tuple = ()
    row_header: bool = False  # the first cell of each row labels it (rendered as <th scope="row">)


@dataclasses.dataclass(frozen=True)
class Paragraph:
    """A paragraph of plain text (escaped when rendered); ``css_class`` e.g. ``"violation"``."""

    text: str
    css_class: str = ""


@dataclasses.dataclass(frozen=True)
class Items:
    """A bullet list of plain-text items, with an ``id``."""

    id: str
    items: tuple
    css_class: str = ""


@dataclasses.dataclass(frozen=True)
class FigureBlock:
    """A figure by name (its PNG is supplied when the page is rendered), its alt text and caption."""

    name: str
    alt: str
    caption: str


@dataclasses.dataclass(frozen=True)
class Section:
    """A section: an ``id``, a heading, a one-line explanation and its blocks."""

    id: str
    heading: str
    explanation: str
    blocks: tuple


@dataclasses.dataclass(frozen=True)
class Png:
    """An encoded figure: its PNG bytes and size in pixels."""

    data: bytes
    width: int
    height: int


# --- rendering -----------------------------------------------------------------------------------

CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: #1b1b1b;
       background: #fff; margin: 0; line-height: 1.45; }
main { max-width: 1100px; margin: 0 auto; padding: 1rem 1.5rem 3rem; }
h1 { font-size: 1.6rem; margin-bottom: 0.2rem; }
h2 { font-size: 1.25rem; border-bottom: 1px solid #ccc; padding-bottom: 0.2rem; margin-top: 2rem; }
p.explanation { color: #555; margin-top: 0; font-style: italic; }
p.summary { font-size: 1.05rem; background: #f3f5f8; border-left: 4px solid #4a6fa5; padding: 0.5rem 0.8rem; }
p.violation, li.violation, ul.violation li { color: #8b0000; font-weight: 600; }
p.warning { color: #8a5a00; font-weight: 600; }
p.ok { color: #1d5e20; }
nav ol { columns: 2; padding-left: 1.2rem; }
table { border-collapse: collapse; margin: 0.6rem 0 1rem; font-size: 0.9rem; }
caption { caption-side: top; text-align: left; font-weight: 600; padding-bottom: 0.3rem; }
th, td { border: 1px solid #d0d0d0; padding: 0.2rem 0.5rem; text-align: left; vertical-align: top; }
thead th { background: #eef1f5; }
td.number { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
tr.chosen td, tr.chosen th { background: #e5f3e5; font-weight: 600; }
tr.unidentifiable td, tr.unidentifiable th { background: #fff4e0; }
tr.violation td, tr.violation th { background: #fde8e8; }
td.wrap { word-break: break-all; font-family: ui-monospace, Menlo, Consolas, monospace; font-size: 0.8rem; }
figure { margin: 0.8rem 0 1.2rem; }
figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { color: #444; font-size: 0.9rem; }
code { font-family: ui-monospace, Menlo, Consolas, monospace; background: #f4f4f4; padding: 0 0.2rem; }
"""


def _attribute(name: str, value: str) -> str:
    return f' {name}="{html.escape(value, quote=True)}"' if value else ""


def _cell(tag: str, cell, extra: str = "") -> str:
    if not isinstance(cell, Cell):
        cell = Cell(str(cell))
    return (f"<{tag}{extra}{_attribute('class', cell.css_class)}{_attribute('style', cell.style)}>"
            f"{html.escape(cell.text)}</{tag}>")


def render_table(table: Table) -> str:
    """A <table id=...> with caption, <thead> and <tbody>; all text escaped."""
    lines = [f'<table id="{html.escape(table.id, quote=True)}">',
             f"<caption>{html.escape(table.caption)}</caption>",
             "<thead><tr>" + "".join(_cell("th", h, ' scope="col"') for h in table.header) + "</tr></thead>",
             "<tbody>"]
    for index, row in enumerate(table.rows):
        css = table.row_classes[index] if index < len(table.row_classes) else ""
        cells = [_cell("th", row[0], ' scope="row"')] if table.row_header else [_cell("td", row[0])]
        cells += [_cell("td", c) for c in row[1:]]
        lines.append(f"<tr{_attribute('class', css)}>" + "".join(cells) + "</tr>")
    lines += ["</tbody>", "</table>"]
    return "\n".join(lines)


def render_figure(block: FigureBlock, png: Png) -> str:
    """A <figure> with the PNG embedded as a base64 data: URI, its alt text and caption."""
    data = base64.b64encode(png.data).decode("ascii")
    return (f'<figure id="figure-{html.escape(block.name, quote=True)}">'
            f'<img src="data:image/png;base64,{data}"{_attribute("alt", block.alt)} '
            f'width="{png.width}" height="{png.height}">'
            f"<figcaption>{html.escape(block.caption)}</figcaption></figure>")


def render_block(block, pngs: dict) -> str:
    """One block of a section as HTML."""
    if isinstance(block, Paragraph):
        return f"<p{_attribute('class', block.css_class)}>{html.escape(block.text)}</p>"
    if isinstance(block, Table):
        return render_table(block)
    if isinstance(block, Items):
        items = "".join(f"<li>{html.escape(item)}</li>" for item in block.items)
        return f'<ul id="{html.escape(block.id, quote=True)}"{_attribute("class", block.css_class)}>{items}</ul>'
    if isinstance(block, FigureBlock):
        return render_figure(block, pngs[block.name])
    raise TypeError(f"unknown report block {type(block).__name__}")


def render_page(title: str, summary: str, summary_class: str, sections, pngs: dict) -> str:
    """The whole report as one HTML5 document (UTF-8, lang="en", inline CSS, no scripts).

    Args:
        title: the page title and <h1>.
        summary: the one-line summary under the title.
        summary_class: extra CSS class of the summary ("warning" where something failed).
        sections: the :class:`Section` list, in order.
        pngs: figure name -> :class:`Png` for every :class:`FigureBlock` in the sections.
    """
    contents = "".join(f'<li><a href="#{html.escape(s.id, quote=True)}">{html.escape(s.heading)}</a></li>'
                       for s in sections)
    parts = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width, initial-scale=1">',
             '<link rel="icon" href="data:,">',  # no favicon request
             f"<title>{html.escape(title)}</title>", f"<style>{CSS}</style>", "</head>", "<body>", "<main>",
             f"<h1>{html.escape(title)}</h1>",
             f'<p class="{html.escape(("summary " + summary_class).strip(), quote=True)}" id="summary-line">'
             f"{html.escape(summary)}</p>",
             f'<nav aria-label="Contents"><ol>{contents}</ol></nav>']
    for section in sections:
        parts.append(f'<section id="{html.escape(section.id, quote=True)}">')
        parts.append(f"<h2>{html.escape(section.heading)}</h2>")
        parts.append(f'<p class="explanation">{html.escape(section.explanation)}</p>')
        parts.extend(render_block(block, pngs) for block in section.blocks)
        parts.append("</section>")
    parts += ["</main>", "</body>", "</html>", ""]
    return "\n".join(parts)
