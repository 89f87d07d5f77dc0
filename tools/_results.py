"""The generated result pages under docs/results/: one helper that rewrites a marked block.

A tool that measures something writes its table between a pair of HTML comment markers in its
page (``<!-- bench:begin -->`` ... ``<!-- bench:end -->``), so the figures on the page are always
the tool's, never typed, and the prose around the block is kept as it is.
"""

from __future__ import annotations

import platform
from pathlib import Path

RESULTS_DIR = Path(__file__).resolve().parent.parent / "docs" / "results"


def replace_between(page: Path, begin: str, end: str, body: str) -> None:
    """Replace the text between the ``begin`` and ``end`` markers of ``page`` with ``body``.

    The markers stay; ``body`` goes on its own lines between them. A page without both markers
    (in that order) is an error that names the page and the markers, and the page is left as it was.
    """
    page = Path(page)
    try:
        text = page.read_text(encoding="utf-8")
    except OSError as e:
        raise SystemExit(f"{page}: cannot read the results page ({e.strerror})") from None
    a, b = text.find(begin), text.find(end)
    if a < 0 or b < a:
        raise SystemExit(f"{page}: no {begin} ... {end} markers to write the table between")
    a += len(begin)
    page.write_text(text[:a] + "\n" + body.strip("\n") + "\n" + text[b:], encoding="utf-8")


def cpu_model(default: str | None = None) -> str:
    """This machine's CPU model as /proc/cpuinfo names it ("model name"), for a results page;
    ``default`` (else the machine type, e.g. x86_64) where it names none."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return default or platform.processor() or platform.machine()
