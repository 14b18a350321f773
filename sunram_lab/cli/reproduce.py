"""``sunram-lab reproduce``: run every notebook headless and write ``reports/``.

Each notebook in ``notebooks/`` is executed top to bottom on the embedded defaults (nbclient),
saved executed and as HTML; its tables (CSV), figures (PNG) and comparisons land in
``reports/<notebook>/`` through ``sunram_lab.report.Report``. The run ends with one table of
"thesis value | our value | verdict" for every compared number, also written as
``reports/comparisons.csv``, and one self-contained page ``reports/index.html``: the verdicts
grouped by notebook, every reproduced figure inline beside its thesis caption, the run's time,
seeds and package versions. ``--check`` exits non-zero when a number marked *reproduced* or
*consistent by construction* left its tolerance; ``--check-only DIR`` checks a report already
written without running anything. Two notebooks run at once (``--jobs``), each in its own process
and kernel, the longest first (by the last run's ``reports/timings.json``).
"""

from __future__ import annotations

import base64
import html
import json
import os
import platform
import sys
import time
import traceback
from importlib import metadata
from pathlib import Path

import pandas as pd

from ..report import COLUMNS, VERDICTS, out_of_tolerance

__all__ = [
    "HELP",
    "EXIT_CODES",
    "notebook_paths",
    "run_notebook",
    "execute_notebook",
    "NotebookFailed",
    "collect_comparisons",
    "format_table",
    "verdict_counts",
    "write_index",
    "check",
    "reproduce",
]

HELP = "run every notebook headless and write reports/ (the thesis's results beside ours)"
EXIT_CODES = {
    0: "every notebook ran (and, with --check, every checked number is within its tolerance)",
    1: "a notebook failed (the report keeps its traceback)",
    4: "--check: a reproduced or by-construction number left its tolerance",
}

#: the checkout's notebooks (not shipped in the wheel: pass --notebooks elsewhere)
NOTEBOOKS_DIR = Path(__file__).resolve().parents[2] / "notebooks"
#: where the README explains each reading of the thesis (linked from the report)
READINGS_LINK = "../README.md#where-the-thesis-leaves-a-choice-open-or-contradicts-itself"
#: packages whose versions the report records
VERSIONED = (
    "sunram_lab",
    "numpy",
    "scipy",
    "pandas",
    "pydicom",
    "opencv-python-headless",
    "trimesh",
    "filterpy",
    "matplotlib",
    "nbclient",
)
#: the notebooks started first when two run at once and no earlier run's times are in the
#: output folder (``timings.json``): the longest (measured: 06 ~330 s, 02 ~210 s, 03 ~130 s of
#: a ~650 s run), so the other core works through the short ones meanwhile
LONGEST_FIRST = ("06", "02", "03")


def notebook_paths(folder: Path = NOTEBOOKS_DIR, only=None) -> list[Path]:
    """Numbered notebooks in ``folder``, in order; ``only`` keeps those whose name starts with
    one of the given prefixes (e.g. ["01", "04"])."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(
            f"no notebooks folder at {folder}; run from a checkout of sunram_lab or pass "
            "--notebooks DIR"
        )
    paths = sorted(p for p in folder.glob("[0-9][0-9]_*.ipynb"))
    if only:
        paths = [p for p in paths if any(p.name.startswith(o) for o in only)]
    if not paths:
        raise FileNotFoundError(f"no notebooks matching {only or '*'} in {folder}")
    return paths


class NotebookFailed(RuntimeError):
    """A notebook's cell failed (or its run died); the message is the whole failure."""


#: how long one wait on a kernel channel lasts before it looks at the socket again, s
CHANNEL_STEP_S = 1.0


def wait_in_steps(channel, step_s: float = CHANNEL_STEP_S) -> None:
    """Make ``channel.get_msg(timeout)`` (a kernel client's asyncio channel) wait in steps of
    ``step_s``, polling the socket anew each step, until ``timeout`` (None: for ever); it
    raises ``queue.Empty`` at the deadline as before.

    Why: nbclient waits for a cell's reply with one ``get_msg`` of the cell's whole timeout.
    On a zmq asyncio socket that one poll can miss the reply's wake-up (the socket's file
    descriptor is edge-triggered, and other traffic on it can take the edge). Then nbclient
    waits on an idle kernel until the timeout. That is nbclient#312, with a widget in the cell.
    We saw it twice in the main job, both times in notebook 05 (the picker widget): 10 min
    idle with TCP channels, and again with the ipc ones. A fresh poll each step sees a message
    that is waiting, so a missed wake-up costs at most ``step_s``."""
    import queue

    get_msg = channel.get_msg

    async def get_msg_in_steps(timeout: float | None = None):
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = step_s if deadline is None else max(deadline - time.monotonic(), 0.0)
            try:
                return await get_msg(timeout=min(step_s, left))
            except queue.Empty:
                if deadline is not None and time.monotonic() >= deadline:
                    raise

    channel.get_msg = get_msg_in_steps


def execute_notebook(path: Path, out_dir: Path, timeout_s: int = 1800) -> None:
    """Execute one notebook in this process (nbclient); write .ipynb and .html to ``out_dir``.

    The executed notebook is written even when a cell fails (nbclient's
    ``CellExecutionError`` then propagates, with the cell's traceback in its message).
    """
    import tempfile

    import nbformat
    from nbclient import NotebookClient
    from nbconvert import HTMLExporter
    from traitlets.config import Config

    nb = nbformat.read(path, as_version=4)
    os.environ.update({"SUNRAM_LAB_REPORTS": str(out_dir), "PYDEVD_DISABLE_FILE_VALIDATION": "1"})
    # The kernel's channels are Unix sockets in a folder of this run's own, not TCP ports on
    # loopback: jupyter_client picks free ports, releases them and lets the kernel bind them, so
    # a kernel started beside another (two notebooks at once) or beside a notebook's own servers
    # (07's twin) can lose a port to them (jupyter/jupyter_client#487, #276). Then nbclient
    # waits on a finished kernel until the cell's timeout: seen once in the main job, notebook
    # 05 idle for 10 min.
    sockets = tempfile.TemporaryDirectory(prefix="sunram-kernel-")
    config = Config({"KernelManager": {"transport": "ipc", "ip": f"{sockets.name}/kernel"}})
    client = NotebookClient(
        nb,
        timeout=timeout_s,
        kernel_name="python3",
        resources={"metadata": {"path": str(path.parent)}},
        config=config,
    )

    def on_start(**_):  # the kernel client exists now: its channels wait in steps
        wait_in_steps(client.kc.shell_channel)
        wait_in_steps(client.kc.iopub_channel)

    client.on_notebook_start = on_start
    try:
        # the kernel's own warnings go to a log beside the notebook, not over the progress bar
        with open(out_dir / f"{path.stem}.kernel.log", "w") as kernel_stderr:
            client.execute(stderr=kernel_stderr)
    finally:
        sockets.cleanup()
        nbformat.write(nb, out_dir / path.name)
        body, _ = HTMLExporter().from_notebook_node(nb)
        (out_dir / f"{path.stem}.html").write_text(body, encoding="utf-8")


#: OpenCV's thread count, read from the environment when it is imported, for processes that are
#: one of several on the cores (two notebooks at once, each forking a pool of workers): their
#: threads would only contend. Measured on 2 cores: the needle finder spends 42 % less CPU a
#: frame on one thread (19.8 -> 11.5 ms over 515 recorded frames, the findings the same value
#: for value) and a closed-loop procedure 15-20 % less. Set at a process's start, never after:
#: ``cv2.setNumThreads`` in a forked worker hangs on the pool it inherited.
OPENCV_THREADS = ("OPENCV_FOR_THREADS_NUM", "1")


def run_notebook(path: Path, out_dir: Path, timeout_s: int = 1800) -> Path:
    """Execute one notebook in a process of its own; the path of its HTML.

    Each notebook gets a fresh Python process (and kernel client), so nothing one notebook's run
    leaves behind in the client — event loops, sockets, threads — can stall the next: in one
    process, nbclient was seen waiting forever on a finished kernel after a few notebooks.

    Raises
    ------
    NotebookFailed
        A cell failed or the run died; the message holds the whole traceback.
    """
    import subprocess

    path, out_dir = Path(path).resolve(), Path(out_dir).resolve()
    failure = out_dir / f"{path.stem}.failure.txt"
    failure.unlink(missing_ok=True)
    code = (
        "import sys, traceback\n"
        "from pathlib import Path\n"
        "from sunram_lab.cli.reproduce import execute_notebook\n"
        "try:\n"
        "    execute_notebook(Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]))\n"
        "except BaseException as exc:\n"
        "    Path(sys.argv[4]).write_text(str(exc) or ''.join(traceback.format_exception(exc)))\n"
        "    sys.exit(1)\n"
    )
    # a whole notebook may take its cells' time and a margin; never longer
    budget_s = timeout_s * 4 + 600
    # the notebooks run beside each other on the cores: OpenCV on one thread in each kernel
    # and in the process pools they fork (``OPENCV_THREADS``), unless the caller's environment
    # says otherwise
    env = dict(os.environ)
    env.setdefault(*OPENCV_THREADS)
    try:
        done = subprocess.run(
            [sys.executable, "-c", code, str(path), str(out_dir), str(timeout_s), str(failure)],
            env=env,
            timeout=budget_s,
            capture_output=True,
            text=True,
        )
    except subprocess.TimeoutExpired:
        raise NotebookFailed(f"{path.name}: still running after {budget_s} s; stopped") from None
    if done.returncode != 0:
        text = failure.read_text() if failure.exists() else (done.stderr or "")[-20000:]
        raise NotebookFailed(text.strip() or f"{path.name}: exit status {done.returncode}")
    return out_dir / f"{path.stem}.html"


def collect_comparisons(out_dir: Path) -> pd.DataFrame:
    """All notebooks' ``comparisons.csv`` in one table (columns ``report.COLUMNS``)."""
    frames = [pd.read_csv(p) for p in sorted(Path(out_dir).glob("*/comparisons.csv"))]
    frames = [f for f in frames if not f.empty]
    if not frames:
        return pd.DataFrame(columns=COLUMNS)
    return pd.concat(frames, ignore_index=True).reindex(columns=COLUMNS)


def _fmt(x) -> str:
    if pd.isna(x):
        return "—"
    if float(x).is_integer():
        return f"{int(x)}"
    return f"{x:.4g}"


def _text(x) -> str:
    return "" if pd.isna(x) else str(x)


def format_table(table: pd.DataFrame) -> str:
    """The closing "thesis value | our value | verdict" table as fixed-width text."""
    rows = [("notebook", "quantity", "thesis value", "our value", "unit", "verdict")]
    for r in table.itertuples():
        rows.append(
            (
                r.notebook[:2],
                str(r.quantity),
                _fmt(r.thesis),
                _fmt(r.ours),
                _text(r.unit),
                _text(getattr(r, "verdict", "")),
            )
        )
    widths = [max(len(row[i]) for row in rows) for i in range(6)]
    lines = [" | ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    return "\n".join(lines)


def verdict_counts(table: pd.DataFrame) -> pd.Series:
    """How many compared numbers carry each verdict (every verdict listed, zeros included)."""
    counts = table["verdict"].value_counts() if len(table) else pd.Series(dtype=int)
    return pd.Series({v: int(counts.get(v, 0)) for v in VERDICTS})


def check(table: pd.DataFrame) -> list[str]:
    """One line per checked number outside its tolerance (empty: all within)."""
    return [
        f"{r.notebook}: {r.quantity}: ours {r.ours:g} vs thesis {_fmt(r.thesis)} "
        f"(tolerance {r.tolerance} {_text(r.unit)})"
        for r in out_of_tolerance(table).itertuples()
    ]


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


#: the lock file of the versions CI and `reproduce` were last verified with (in the checkout)
CONSTRAINTS = Path(__file__).resolve().parents[2] / "constraints.txt"


def lock_differences(constraints: Path = CONSTRAINTS) -> dict[str, tuple[str, str]] | None:
    """The installed packages whose version differs from ``constraints.txt``:
    ``{name: (locked, installed)}``; None where there is no lock file (an installed wheel)."""
    if not constraints.exists():
        return None
    out = {}
    for line in constraints.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if "==" not in line:
            continue
        name, locked = (part.strip() for part in line.split("==", 1))
        try:
            installed = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue  # an extra's package not installed here
        if installed != locked:
            out[name] = (locked, installed)
    return out


def _lock_html() -> str:
    diff = lock_differences()
    if diff is None:
        return ""
    if not diff:
        return " Every installed package is at its version in <code>constraints.txt</code>."
    listed = ", ".join(f"{html.escape(k)} {v[1]} (locked {v[0]})" for k, v in sorted(diff.items()))
    return f" Installed versions that differ from <code>constraints.txt</code>: {listed}."


def _figures_html(folder: Path) -> str:
    captions = {}
    if (folder / "figures.json").exists():
        captions = json.loads((folder / "figures.json").read_text())
    parts = []
    for name, caption in captions.items():
        png = folder / f"{name}.png"
        if not png.exists():
            continue
        data = base64.b64encode(png.read_bytes()).decode("ascii")
        label = html.escape(caption) if caption else f"{html.escape(name)} (ours; no thesis figure)"
        parts.append(
            "<figure><img alt='"
            + html.escape(name)
            + "' src='data:image/png;base64,"
            + data
            + "'><figcaption><b>"
            + html.escape(name)
            + "</b> — thesis: "
            + label
            + "</figcaption></figure>"
        )
    return "".join(parts)


_STYLE = (
    "body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}"
    "table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:2px 6px}"
    "tr.out td{background:#fdd}figure{display:inline-block;width:45%;vertical-align:top;margin:1%}"
    "figure img{width:100%}figcaption{font-size:12px}"
    ".reproduced{color:#060}.consistent{color:#046}.documented{color:#850}"
    ".not{color:#a00}.beyond{color:#555}"
)


def write_index(out_dir: Path, table: pd.DataFrame, runs: list[dict], seconds: float) -> Path:
    """The self-contained report page: verdicts by notebook, figures inline, run details."""
    out_dir = Path(out_dir)
    counts = verdict_counts(table)
    bad = set(out_of_tolerance(table).index)
    sections = []
    for run in runs:
        name = run["notebook"]
        rows = table[table["notebook"] == name]
        body = []
        for i, r in rows.iterrows():
            css = str(r["verdict"]).split()[0]
            row_class = "out" if i in bad else ""
            body.append(
                f"<tr class='{row_class}'><td>{html.escape(str(r['quantity']))}</td>"
                f"<td>{_fmt(r['thesis'])}</td><td>{_fmt(r['ours'])}</td>"
                f"<td>{html.escape(_text(r['unit']))}</td>"
                f"<td class='{css}'>{html.escape(str(r['verdict']))}</td>"
                f"<td>{html.escape(_text(r['tolerance']))}</td>"
                f"<td>{html.escape(_text(r['reason']))}</td></tr>"
            )
        folder = out_dir / name
        settings = {}
        if (folder / "settings.json").exists():
            settings = json.loads((folder / "settings.json").read_text())
        error = ""
        if run["status"] != "ok":
            error = f"<pre>{html.escape(run.get('traceback', ''))}</pre>"
        sections.append(
            f"<h2 id='{html.escape(name)}'>{html.escape(name)}</h2>"
            f"<p>{run['seconds']:.0f} s, {html.escape(run['status'])}; settings "
            f"{html.escape(json.dumps(settings), quote=False)}; "
            f"<a href='{html.escape(name)}.html'>the executed notebook</a></p>"
            + error
            + "<table><tr><th>quantity</th><th>thesis</th><th>ours</th><th>unit</th>"
            "<th>verdict</th><th>tolerance</th><th>reason</th></tr>"
            + "".join(body)
            + "</table>"
            + _figures_html(folder)
        )
    legend = "".join(
        f"<li><b>{html.escape(v)}</b> ({counts[v]}): {html.escape(m)}</li>"
        for v, m in VERDICTS.items()
    )
    versions = ", ".join(f"{k} {v}" for k, v in _versions().items())
    doc = (
        "<!DOCTYPE html><html><head><meta charset='utf-8'>"
        f"<title>sunram_lab: reproduced results</title><style>{_STYLE}</style></head><body>"
        "<h1>sunram_lab — the results of Kuijper 2024, reproduced</h1>"
        f"<p>{len(table)} numbers compared in {len(runs)} notebooks, run in {seconds:.0f} s "
        f"on {time.strftime('%Y-%m-%d %H:%M')}; {versions}.{_lock_html()}</p>"
        f"<ul>{legend}</ul><p>Each reading of the thesis is explained in the README's "
        f"<a href='{READINGS_LINK}'>readings and inconsistencies table</a>.</p>"
        + "".join(sections)
        + "</body></html>"
    )
    path = out_dir / "index.html"
    path.write_text(doc, encoding="utf-8")
    return path


def _failure_text(exc: BaseException) -> str:
    """The whole failure: a cell's error output as nbclient reports it, or the traceback."""
    if isinstance(exc, NotebookFailed):
        return str(exc)
    return "".join(traceback.format_exception(exc))


def reproduce(
    out_dir: Path,
    only=None,
    timeout_s: int = 1800,
    notebooks: Path = NOTEBOOKS_DIR,
    check_tolerances: bool = False,
    jobs: int = 2,
) -> int:
    """Run the notebooks, write the reports, print the closing table; the exit status.

    ``jobs`` notebooks run at once (each in its own process and kernel, so their numbers do
    not depend on it), the longest first (``_start_order``); the report lists them in order.
    """
    from concurrent.futures import ThreadPoolExecutor, as_completed

    from tqdm import tqdm

    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = notebook_paths(notebooks, only=only)
    start = time.perf_counter()

    def one(path):
        t0 = time.perf_counter()
        run = {"notebook": path.stem, "status": "ok", "traceback": ""}
        try:
            run_notebook(path, out_dir, timeout_s)
        except Exception as exc:  # noqa: BLE001 - every notebook is reported, then the run fails
            lines = str(exc).strip().splitlines() or [type(exc).__name__]
            run["status"] = f"FAILED: {type(exc).__name__}: {lines[-1]}"
            run["traceback"] = _failure_text(exc)
            (out_dir / path.stem).mkdir(exist_ok=True)
            (out_dir / path.stem / "failure.txt").write_text(run["traceback"])
        run["seconds"] = time.perf_counter() - t0
        return run

    done = {}
    bar = tqdm(total=len(paths), desc="notebooks", unit="nb", file=sys.stderr, dynamic_ncols=True)
    with ThreadPoolExecutor(max_workers=max(1, int(jobs))) as pool:
        futures = {pool.submit(one, p): p for p in _start_order(paths, out_dir)}
        for future in as_completed(futures):
            done[futures[future]] = future.result()
            bar.set_postfix_str(futures[future].stem)
            bar.update()
    bar.close()
    runs = [done[p] for p in paths]
    timings = {r["notebook"]: round(r["seconds"], 1) for r in runs if r["status"] == "ok"}
    (out_dir / "timings.json").write_text(json.dumps(timings, indent=1))
    table = collect_comparisons(out_dir)
    table = table[table["notebook"].isin([r["notebook"] for r in runs])].reset_index(drop=True)
    table.to_csv(out_dir / "comparisons.csv", index=False)
    index = write_index(out_dir, table, runs, time.perf_counter() - start)
    print()
    for run in runs:
        print(f"{run['notebook']}: {run['status']} ({run['seconds']:.0f} s)")
    print(f"\nreport: {index}\n")
    print(format_table(table))
    print("\nverdicts: " + ", ".join(f"{v} {n}" for v, n in verdict_counts(table).items()))
    failed = [r["notebook"] for r in runs if r["status"] != "ok"]
    if failed:
        print(
            f"\n{len(failed)} notebook(s) failed: {', '.join(failed)} (tracebacks in the report)",
            file=sys.stderr,
        )
        return 1
    if check_tolerances:
        return _report_check(table)
    return 0


def _start_order(paths: list[Path], out_dir: Path) -> list[Path]:
    """The notebooks longest first: by an earlier run's times in ``out_dir/timings.json``,
    else ``LONGEST_FIRST`` and then the rest in order."""
    try:
        seconds = json.loads((out_dir / "timings.json").read_text())
    except (OSError, ValueError):
        seconds = {}
    if seconds:
        return sorted(paths, key=lambda p: -float(seconds.get(p.stem, 0.0)))
    rank = {prefix: i for i, prefix in enumerate(LONGEST_FIRST)}
    return sorted(paths, key=lambda p: rank.get(p.stem[:2], len(rank)))


def _report_check(table: pd.DataFrame) -> int:
    problems = check(table)
    if problems:
        print("\nout of tolerance:\n  " + "\n  ".join(problems), file=sys.stderr)
        return 4
    n = int(table["verdict"].isin(("reproduced", "consistent by construction")).sum())
    print(f"\ncheck: all {n} reproduced / by-construction numbers within their tolerances")
    return 0


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="reports", help="output folder (default: reports/)")
    parser.add_argument("--only", nargs="*", help="notebook prefixes to run, e.g. 01 04")
    parser.add_argument("--timeout", type=int, default=1800, help="seconds per notebook cell")
    parser.add_argument(
        "--jobs",
        type=int,
        default=2,
        help="notebooks run at once, each in its own kernel (default 2: the machine's cores)",
    )
    parser.add_argument(
        "--notebooks", type=Path, default=NOTEBOOKS_DIR, help="folder of the numbered notebooks"
    )
    parser.add_argument(
        "--check",
        action="store_true",
        help="exit 4 when a reproduced or by-construction number left its tolerance",
    )
    parser.add_argument(
        "--check-only",
        type=Path,
        metavar="DIR",
        help="check the comparisons of a report already written in DIR; run nothing",
    )


def run(args) -> int:
    if args.check_only is not None:
        path = args.check_only / "comparisons.csv"
        if not path.is_file():
            print(
                f"sunram-lab reproduce: no {path}; run `sunram-lab reproduce` first",
                file=sys.stderr,
            )
            return 1
        return _report_check(pd.read_csv(path))
    return reproduce(
        Path(args.out),
        only=args.only,
        timeout_s=args.timeout,
        notebooks=args.notebooks,
        check_tolerances=args.check,
        jobs=args.jobs,
    )
