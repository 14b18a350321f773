"""The twin's frames make their physical needle on first access (``SimFrame.needle``)."""

import dataclasses

import numpy as np

from sunram_lab.studies import closed_loop
from sunram_lab.studies.across_worlds import AcrossWorldsSettings
from sunram_lab.twin import devices


def test_a_frames_needle_made_late_is_the_needle_at_its_acquisition(monkeypatch):
    """A frame's needle is made when first asked for (most frames a loop receives while the
    robot settles are discarded unseen): asked for only after the procedure (the robot long
    past it: re-insertions, the tissue bending the shaft, the lab world), it is the needle the
    robot had at the frame's acquisition, point for point."""
    acquired, at_the_time = [], []
    acquire = devices.SimulatedScanner.acquire

    def recording(self, plane):
        frame = acquire(self, plane)
        if frame is not None:
            acquired.append(frame)
            at_the_time.append(self.robot.needle_at(frame.acquired_s))
        return frame

    monkeypatch.setattr(devices.SimulatedScanner, "acquire", recording)
    settings = dataclasses.replace(AcrossWorldsSettings().procedure, world="lab")
    row = closed_loop.run_procedure(4001, "closed", settings)
    assert row["reinsertions"] >= 1 and len(acquired) > 50
    late = [f for f in acquired if callable(f._needle)]  # never asked for during the loop
    assert len(late) > 10
    for frame, needle in zip(acquired, at_the_time, strict=True):
        assert np.array_equal(frame.needle.points_rbf_mm, needle.points_rbf_mm)
