"""``sunram-lab reproduce``: verdicts in the report, --check that fails on a perturbed number,
a self-contained index.html, and failures that keep their traceback."""

from __future__ import annotations

import nbformat
import pandas as pd
import pytest

from sunram_lab.cli import main, reproduce
from sunram_lab.report import Report


def _notebook(folder, name, source):
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell(source)]
    nb.metadata["kernelspec"] = {
        "name": "python3",
        "display_name": "Python 3",
        "language": "python",
    }
    path = folder / f"{name}.ipynb"
    nbformat.write(nb, path)
    return path


TINY = (
    "import matplotlib\n"
    "matplotlib.use('Agg')\n"
    "import matplotlib.pyplot as plt\n"
    "from sunram_lab.report import Report\n"
    "r = Report('98_tiny', settings={'SEED': 3})\n"
    "r.compare('answer', thesis=42, ours=6 * 7 + OFFSET, verdict='reproduced', tolerance=0.5)\n"
    "r.compare('ours only', thesis=None, ours=1.0, verdict='beyond the thesis')\n"
    "fig, ax = plt.subplots(); ax.plot([0, 1]); r.figure(fig, 'fig_9')\n"
)


@pytest.fixture
def notebooks(tmp_path):
    folder = tmp_path / "notebooks"
    folder.mkdir()
    return folder


def test_a_run_writes_verdicts_an_inline_page_and_passes_its_check(notebooks, tmp_path, capsys):
    _notebook(notebooks, "98_tiny", "OFFSET = 0\n" + TINY)
    out = tmp_path / "reports"
    assert main(["reproduce", "--notebooks", str(notebooks), "--out", str(out), "--check"]) == 0
    table = pd.read_csv(out / "comparisons.csv")
    assert list(table["verdict"]) == ["reproduced", "beyond the thesis"]
    assert bool(table.loc[0, "within"])
    page = (out / "index.html").read_text()
    assert "data:image/png;base64," in page  # the figure inline: the page stands alone
    assert "Fig. 9: the Sunram 7" in page  # beside its thesis caption
    assert '{"SEED": 3}' in page and "numpy" in page
    printed = capsys.readouterr().out
    assert "verdicts: reproduced 1" in printed and "beyond the thesis 1" in printed


def test_the_kernels_run_opencv_on_one_thread(notebooks, tmp_path, monkeypatch):
    """Two notebooks run at once on the cores: each kernel's OpenCV on one thread
    (``OPENCV_THREADS``), set for the kernel even when this process has none."""
    monkeypatch.delenv("OPENCV_FOR_THREADS_NUM", raising=False)
    _notebook(
        notebooks, "97_threads",
        "import cv2\nfrom sunram_lab.report import Report\nr = Report('97_threads')\n"
        "r.compare('threads', thesis=None, ours=cv2.getNumThreads(),\n"
        "          verdict='beyond the thesis')\n",
    )  # fmt: skip
    out = tmp_path / "reports"
    assert main(["reproduce", "--notebooks", str(notebooks), "--out", str(out)]) == 0
    assert pd.read_csv(out / "comparisons.csv")["ours"].tolist() == [1]


def test_check_fails_when_a_reproduced_number_is_perturbed(notebooks, tmp_path, capsys):
    _notebook(notebooks, "98_tiny", "OFFSET = 0.8\n" + TINY)  # 42.8: outside ±0.5
    out = tmp_path / "reports"
    assert main(["reproduce", "--notebooks", str(notebooks), "--out", str(out), "--check"]) == 4
    assert "answer: ours 42.8 vs thesis 42" in capsys.readouterr().err
    assert main(["reproduce", "--check-only", str(out)]) == 4
    assert main(["reproduce", "--notebooks", str(notebooks), "--out", str(out)]) == 0


def test_a_failing_notebook_keeps_its_traceback(notebooks, tmp_path, capsys):
    _notebook(notebooks, "97_broken", "def inner():\n    raise KeyError('no such key')\ninner()\n")
    out = tmp_path / "reports"
    assert main(["reproduce", "--notebooks", str(notebooks), "--out", str(out)]) == 1
    failure = (out / "97_broken" / "failure.txt").read_text()
    assert "inner()" in failure and "KeyError" in failure  # the whole traceback, not its tail
    assert "no such key" in (out / "index.html").read_text()
    assert (out / "97_broken.ipynb").exists()  # the executed notebook, up to the failure


def test_format_table_marks_missing_thesis_values():
    table = pd.DataFrame(
        [
            {
                "notebook": "01_x",
                "quantity": "q",
                "thesis": None,
                "ours": 1.5,
                "unit": "mm",
                "source": "s",
                "verdict": "beyond the thesis",
            }
        ]
    )
    assert "—" in reproduce.format_table(table)


def test_notebook_paths_rejects_unknown_prefix():
    with pytest.raises(FileNotFoundError, match="no notebooks matching"):
        reproduce.notebook_paths(only=["98"])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"verdict": "roughly"}, "verdict must be one of"),
        ({"verdict": "reproduced"}, "needs a tolerance"),
        ({"verdict": "documented deviation"}, "needs a one-line reason"),
        ({"verdict": "reproduced", "tolerance": -1}, "finite number >= 0"),
    ],
)
def test_report_rejects_a_comparison_without_its_verdict(tmp_path, monkeypatch, kwargs, message):
    monkeypatch.setenv("SUNRAM_LAB_REPORTS", str(tmp_path))
    r = Report("96_reject")
    with pytest.raises(ValueError, match=message):
        r.compare("q", thesis=1.0, ours=1.0, **kwargs)


def test_report_check_names_the_number_out_of_tolerance(tmp_path, monkeypatch):
    monkeypatch.setenv("SUNRAM_LAB_REPORTS", str(tmp_path))
    r = Report("95_check")
    r.compare("fine", thesis=1.0, ours=1.2, verdict="reproduced", tolerance=0.5)
    r.compare(
        "drifted", thesis=None, ours=0.3, verdict="consistent by construction", tolerance=(0.0, 0.1)
    )
    with pytest.raises(AssertionError, match="drifted: ours 0.3"):
        r.check()


def test_the_report_names_installed_versions_that_differ_from_the_lock(tmp_path):
    from importlib import metadata

    from sunram_lab.cli.reproduce import CONSTRAINTS, lock_differences

    numpy_version = metadata.version("numpy")
    lock = tmp_path / "constraints.txt"
    lock.write_text(
        "# comment\nnumpy==0.0.1\n"
        f"scipy=={metadata.version('scipy')}\nnot-a-package-here==1.0\n"
    )
    assert lock_differences(lock) == {"numpy": ("0.0.1", numpy_version)}
    assert lock_differences(tmp_path / "missing.txt") is None
    assert CONSTRAINTS.name == "constraints.txt" and CONSTRAINTS.exists()


def test_the_longest_notebooks_start_first(tmp_path):
    """Two notebooks run at once, the longest first: by the last run's timings.json, else the
    three measured longest (06, 02, 03); the report lists them in order whatever the start."""
    paths = [tmp_path / f"0{i}_x.ipynb" for i in range(1, 8)]
    assert [p.stem[:2] for p in reproduce._start_order(paths, tmp_path)] == [
        "06", "02", "03", "01", "04", "05", "07"
    ]  # fmt: skip
    (tmp_path / "timings.json").write_text('{"05_x": 90.0, "01_x": 5.0, "07_x": 120.0}')
    assert [p.stem[:2] for p in reproduce._start_order(paths, tmp_path)][:3] == ["07", "05", "01"]


def test_a_channel_waits_in_steps_and_sees_a_message_a_long_wait_would_miss():
    import asyncio
    import queue

    from sunram_lab.cli.reproduce import wait_in_steps

    class MissedWakeUp:
        """A channel whose message is there from the 3rd look on, but whose first wait never
        wakes for it (the missed edge): a single long get_msg waits its whole timeout."""

        def __init__(self):
            self.looks = []

        async def get_msg(self, timeout=None):
            self.looks.append(timeout)
            if len(self.looks) >= 3:
                return {"msg": "reply"}
            await asyncio.sleep(timeout)
            raise queue.Empty

    channel = MissedWakeUp()
    wait_in_steps(channel, step_s=0.01)
    assert asyncio.run(channel.get_msg(timeout=60)) == {"msg": "reply"}
    assert len(channel.looks) == 3 and max(channel.looks) <= 0.01
    assert asyncio.run(channel.get_msg(timeout=None)) == {"msg": "reply"}  # for ever: in steps

    class Silent(MissedWakeUp):
        async def get_msg(self, timeout=None):
            self.looks.append(timeout)
            await asyncio.sleep(timeout)
            raise queue.Empty

    silent = Silent()
    wait_in_steps(silent, step_s=0.01)
    with pytest.raises(queue.Empty):  # nothing comes: Empty at the deadline, as before
        asyncio.run(silent.get_msg(timeout=0.05))
    assert 1 <= len(silent.looks) <= 7 and max(silent.looks) <= 0.01  # 0.05 s in 0.01 s steps
