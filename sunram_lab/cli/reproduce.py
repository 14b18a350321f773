"""``sunram-lab reproduce``: run every notebook headless and write ``reports/``.

Each notebook in ``notebooks/`` is executed top to bottom on the embedded defaults (nbclient),
saved executed and as HTML; its tables (CSV), figures (PNG) and comparisons land in
``reports/<notebook>/`` through ``sunram_lab.report.Report``. The run ends with one table of
"thesis value | our value" for every number reproduced, also written as
``reports/comparisons.csv`` and ``reports/index.html``.
"""

from __future__ import annotations

import html
import os
import sys
import time
from pathlib import Path

import pandas as pd

__all__ = [
    "HELP",
    "EXIT_CODES",
    "notebook_paths",
    "run_notebook",
    "collect_comparisons",
    "reproduce",
]

HELP = "run every notebook headless and write reports/ (the thesis's results beside ours)"
EXIT_CODES = {0: "every notebook ran", 1: "a notebook failed (the report says which and why)"}

#: the checkout's notebooks (not shipped in the wheel: pass --notebooks elsewhere)
NOTEBOOKS_DIR = Path(__file__).resolve().parents[2] / "notebooks"


def notebook_paths(folder: Path = NOTEBOOKS_DIR, only=None) -> list[Path]:
    """Numbered notebooks in ``folder``, in order; ``only`` keeps those whose name starts with
    one of the given prefixes (e.g. ["01", "04"])."""
    paths = sorted(p for p in folder.glob("[0-9][0-9]_*.ipynb"))
    if only:
        paths = [p for p in paths if any(p.name.startswith(o) for o in only)]
    if not paths:
        raise FileNotFoundError(f"no notebooks matching {only or '*'} in {folder}")
    return paths


def run_notebook(path: Path, out_dir: Path, timeout_s: int = 1800) -> Path:
    """Execute one notebook with reports going to ``out_dir``; write .ipynb and .html there."""
    import nbformat
    from nbclient import NotebookClient
    from nbconvert import HTMLExporter

    nb = nbformat.read(path, as_version=4)
    env_before = os.environ.get("SUNRAM_LAB_REPORTS")
    os.environ["SUNRAM_LAB_REPORTS"] = str(out_dir)
    try:
        client = NotebookClient(
            nb,
            timeout=timeout_s,
            kernel_name="python3",
            resources={"metadata": {"path": str(path.parent)}},
        )
        client.execute()
    finally:
        if env_before is None:
            os.environ.pop("SUNRAM_LAB_REPORTS", None)
        else:
            os.environ["SUNRAM_LAB_REPORTS"] = env_before
    nbformat.write(nb, out_dir / path.name)
    body, _ = HTMLExporter().from_notebook_node(nb)
    html_path = out_dir / f"{path.stem}.html"
    html_path.write_text(body, encoding="utf-8")
    return html_path


def collect_comparisons(out_dir: Path) -> pd.DataFrame:
    """All notebooks' ``comparisons.csv`` in one table."""
    frames = [pd.read_csv(p) for p in sorted(out_dir.glob("*/comparisons.csv"))]
    if not frames:
        return pd.DataFrame(columns=["notebook", "quantity", "thesis", "ours", "unit", "source"])
    return pd.concat(frames, ignore_index=True)


def _fmt(x) -> str:
    if pd.isna(x):
        return "—"
    if float(x).is_integer():
        return f"{int(x)}"
    return f"{x:.4g}"


def format_table(table: pd.DataFrame) -> str:
    """The closing "thesis value | our value" table as fixed-width text."""
    rows = [("notebook", "quantity", "thesis value", "our value", "unit", "source")]
    for r in table.itertuples():
        rows.append(
            (
                r.notebook[:2],
                str(r.quantity),
                _fmt(r.thesis),
                _fmt(r.ours),
                "" if pd.isna(r.unit) else str(r.unit),
                "" if pd.isna(r.source) else str(r.source),
            )
        )
    widths = [max(len(row[i]) for row in rows) for i in range(6)]
    lines = [" | ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    return "\n".join(lines)


def _write_index(out_dir: Path, table: pd.DataFrame, runs: list[tuple[str, float, str]]) -> Path:
    links = "".join(
        f"<li><a href='{html.escape(n)}.html'>{html.escape(n)}</a> — {secs:.0f} s, {status}</li>"
        for n, secs, status in runs
    )
    doc = (
        "<html><head><meta charset='utf-8'><title>sunram_lab: reproduced results</title></head>"
        "<body><h1>sunram_lab — reproduced results of Kuijper 2024</h1>"
        f"<h2>Notebooks</h2><ul>{links}</ul>"
        "<h2>Thesis value | our value</h2>"
        f"{table.to_html(index=False, na_rep='—', float_format=lambda v: f'{v:.4g}')}"
        "</body></html>"
    )
    path = out_dir / "index.html"
    path.write_text(doc, encoding="utf-8")
    return path


def reproduce(out_dir: Path, only=None, timeout_s: int = 1800) -> int:
    """Run the notebooks, write the reports, print the closing table; 0 when all ran."""
    from tqdm import tqdm

    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = notebook_paths(only=only)
    runs, failed = [], []
    bar = tqdm(paths, desc="notebooks", unit="nb", file=sys.stderr)
    for path in bar:
        bar.set_postfix_str(path.stem)
        t0 = time.perf_counter()
        try:
            run_notebook(path, out_dir, timeout_s)
            status = "ok"
        except Exception as exc:  # report every notebook, then fail the run
            status = f"FAILED: {type(exc).__name__}: {str(exc).strip().splitlines()[-1][:300]}"
            failed.append(path.name)
        runs.append((path.stem, time.perf_counter() - t0, status))
    table = collect_comparisons(out_dir)
    table.to_csv(out_dir / "comparisons.csv", index=False)
    index = _write_index(out_dir, table, runs)
    print()
    for name, secs, status in runs:
        print(f"{name}: {status} ({secs:.0f} s)")
    print(f"\nreport: {index}\n")
    print(format_table(table))
    if failed:
        print(f"\n{len(failed)} notebook(s) failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="reports", help="output folder (default: reports/)")
    parser.add_argument("--only", nargs="*", help="notebook prefixes to run, e.g. 01 04")
    parser.add_argument("--timeout", type=int, default=1800, help="seconds per notebook cell")


def run(args) -> int:
    return reproduce(Path(args.out), only=args.only, timeout_s=args.timeout)
