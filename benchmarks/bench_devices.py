"""Device links on the twin: time per set-point exchange over the pty against the 100 ms cycle,
Access-i REST call latency, and image delivery against the sequence's frame interval.

Run: ``python benchmarks/bench_devices.py``. Prints ratios (smaller is more headroom).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from sunram_lab.feedback.scanplane import scan_plane
from sunram_lab.hardware.accessi import AccessiClient, AccessiSettings
from sunram_lab.hardware.controller import Controller, ControllerSettings
from sunram_lab.hardware.igtl import IgtlClient, plane_message
from sunram_lab.twin.lab import DigitalLab, LabSettings
from sunram_lab.world.realtime import RealtimeSettings


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        run(Path(tmp))


def run(folder: Path) -> None:
    settings = LabSettings(
        serial_link=folder / "tty",
        accessi_port=0,
        accessi_ws_port=0,
        igtl_port=0,
        preset="ideal",
        stepper_hz=10_000.0,
        realtime=RealtimeSettings(),
    )
    with DigitalLab(settings) as lab:
        fast = ControllerSettings(cycle_s=1e-4, stepper_hz=10_000.0, max_steps_per_cycle=1)
        with Controller(lab.endpoints()["serial"], fast) as robot:
            t0 = time.perf_counter()
            result = robot.move_to([0, 0, 0, 0, -66])  # 100 one-step set-points
            per_frame = (time.perf_counter() - t0) / result.frames
        print(
            f"set-point exchange (M + ACK + DONE, pty): {per_frame * 1e3:.2f} ms "
            f"= {per_frame / 0.1:.3f} of the 100 ms cycle"
        )
        plane = scan_plane(lab.controller.true_q(), lab.rbf_from_pcs)
        s = AccessiSettings(
            port=lab.accessi.port, ws_port=lab.accessi.ws_port, verify=lab.accessi.cert_path
        )
        with AccessiClient(s) as mr:
            t = []
            for _ in range(20):
                t0 = time.perf_counter()
                mr.call("hostControl/getState", method="GET")
                t.append(time.perf_counter() - t0)
            print(
                f"Access-i REST call: median {statistics.median(t) * 1e3:.1f} ms "
                f"= {statistics.median(t) / 0.1:.3f} of a cycle"
            )
            mr.open_interactive()
            mr.set_slice(plane)
            mr.connect_images()
            mr.start()
            mr.next_frame(3.0)
            gaps, dropped = [], 0
            last = time.monotonic()
            for _ in range(30):
                f = mr.next_frame(3.0)
                gaps.append(f.received_s - last)
                last = f.received_s
                dropped += f.dropped
            interval = settings.realtime.sequence.frame_interval_s
            print(
                f"image stream (256², 30 Hz): median gap {np.median(gaps) * 1e3:.1f} ms "
                f"= {np.median(gaps) / interval:.2f} × the frame interval, {dropped} dropped"
            )
        with IgtlClient("127.0.0.1", lab.igtl.port) as slicer:
            t = []
            for _ in range(10):
                t0 = time.perf_counter()
                slicer.send(plane_message(plane))
                slicer.wait_for("IMAGE_0", 5.0)
                t.append(time.perf_counter() - t0)
            print(
                f"OpenIGTLink PLANE_0 -> IMAGE_0: median {statistics.median(t) * 1e3:.1f} ms "
                f"= {statistics.median(t) / interval:.2f} × the frame interval"
            )


if __name__ == "__main__":
    main()
