"""Every figure of an HTML report loads in a real browser.

``images_that_do_not_load(page, path)`` opens an HTML file in chromium and returns every
``<img>`` that did not decode (``naturalWidth`` 0): a missing file, a corrupt PNG, a bad data
URI. It is meant for ``reports/index.html`` as ``sunram-lab reproduce`` writes it: set
``SUNRAM_LAB_INDEX_HTML`` to that file to check the main job's report; without it, a real
``reproduce`` run over a tiny notebook writes the page checked. The function itself is tested
on small pages: a report built with the library's ``Report`` writer (a figure saved as PNG,
shown linked and inline) and a page of broken images, which must all be caught.
"""

from __future__ import annotations

import base64
import os
from pathlib import Path

import pytest

pytestmark = pytest.mark.browser

IMAGES_SETTLE_MS = 30_000
INDEX_ENV = "SUNRAM_LAB_INDEX_HTML"


def images_that_do_not_load(page, path) -> tuple[int, list[str]]:
    """Open the HTML file ``path`` and wait until every image has loaded or failed.

    Returns
    -------
    n_images : int, the ``<img>`` elements on the page.
    broken : list of str, the ``src`` (cut to 120 characters) of each image that did not
        decode to a picture (``naturalWidth`` 0), in page order.
    """
    page.goto(Path(path).resolve().as_uri(), wait_until="load")
    page.wait_for_function(
        "Array.from(document.images).every(img => img.complete)", timeout=IMAGES_SETTLE_MS
    )
    images = page.evaluate(
        "Array.from(document.images).map(img => [img.getAttribute('src') || '', img.naturalWidth])"
    )
    return len(images), [src[:120] for src, width in images if not width > 0]


def _png_bytes() -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import io

    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 1.5))
    ax.plot([0, 1, 2], [0, 1, 0])
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=50)
    plt.close(fig)
    return buf.getvalue()


def test_a_reports_figures_load_linked_and_inline(page, tmp_path, monkeypatch):
    """A figure written by ``Report.figure`` shows, linked as a file and inlined as data."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sunram_lab.report import Report

    monkeypatch.setenv("SUNRAM_LAB_REPORTS", str(tmp_path))
    report = Report("00_browser_check")
    fig, ax = plt.subplots(figsize=(3, 2))
    ax.plot([0, 1, 2], [1, 0, 1])
    report.figure(fig, "line")
    plt.close(fig)
    png = tmp_path / "00_browser_check" / "line.png"
    inline = base64.b64encode(png.read_bytes()).decode("ascii")
    index = tmp_path / "index.html"
    index.write_text(
        "<html><body><h1>report</h1>"
        "<img src='00_browser_check/line.png' alt='linked'>"
        f"<img src='data:image/png;base64,{inline}' alt='inline'>"
        "</body></html>",
        encoding="utf-8",
    )
    n_images, broken = images_that_do_not_load(page, index)
    assert (n_images, broken) == (2, [])


def test_broken_images_are_caught(page, tmp_path):
    """A missing file, a corrupt PNG, an empty and a garbage data URI: four of five broken.

    (A PNG cut after part of its pixel data still decodes partly in chromium and counts as
    loaded: the check finds figures that do not show, not figures that show incomplete.)
    """
    png = _png_bytes()
    (tmp_path / "good.png").write_bytes(png)
    (tmp_path / "corrupt.png").write_bytes(png[:40])  # the header, then nothing
    garbage = base64.b64encode(b"this is not a picture " * 20).decode("ascii")
    page_path = tmp_path / "broken.html"
    page_path.write_text(
        "<html><body>"
        "<img src='good.png'>"
        "<img src='missing.png'>"
        "<img src='corrupt.png'>"
        "<img src='data:image/png;base64,'>"
        f"<img src='data:image/png;base64,{garbage}'>"
        "</body></html>",
        encoding="utf-8",
    )
    n_images, broken = images_that_do_not_load(page, page_path)
    assert n_images == 5
    assert broken[:3] == ["missing.png", "corrupt.png", "data:image/png;base64,"]
    assert len(broken) == 4 and broken[3].startswith("data:image/png;base64,dGhpcyBpcyBub3")


def _reproduced_index(tmp_path) -> Path:
    """A real ``sunram-lab reproduce`` run over a tiny notebook with two figures."""
    import nbformat

    from sunram_lab.cli import main

    folder = tmp_path / "notebooks"
    folder.mkdir()
    nb = nbformat.v4.new_notebook()
    nb.cells = [
        nbformat.v4.new_code_cell(
            "import matplotlib\nmatplotlib.use('Agg')\nimport matplotlib.pyplot as plt\n"
            "from sunram_lab.report import Report\nr = Report('97_figures')\n"
            "for name in ('fig_9', 'ours_only'):\n"
            "    fig, ax = plt.subplots(); ax.plot([0, 1], [1, 0]); r.figure(fig, name)\n"
            "r.compare('q', thesis=1.0, ours=1.0, verdict='reproduced', tolerance=0.1)\n"
        )
    ]
    nb.metadata["kernelspec"] = {
        "name": "python3",
        "display_name": "Python 3",
        "language": "python",
    }
    nbformat.write(nb, folder / "97_figures.ipynb")
    out = tmp_path / "reports"
    assert main(["reproduce", "--notebooks", str(folder), "--out", str(out)]) == 0
    return out / "index.html"


def test_the_reproduced_index_shows_every_figure(page, tmp_path):
    """``reports/index.html`` as ``sunram-lab reproduce`` writes it: it shows figures, and every
    one loads. ``$SUNRAM_LAB_INDEX_HTML`` checks a given report (e.g. the main job's); without
    it, a real run of ``reproduce`` over a tiny notebook writes the page to check."""
    given = os.environ.get(INDEX_ENV)
    if given and not Path(given).is_file():
        pytest.fail(f"{INDEX_ENV}={given}: no such file")
    index = Path(given) if given else _reproduced_index(tmp_path)
    n_images, broken = images_that_do_not_load(page, index)
    assert n_images > 0, f"{index} shows no figure"
    assert broken == [], f"{len(broken)} of {n_images} figures in {index} do not load: {broken}"
