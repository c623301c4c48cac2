"""The CLI's one-line progress display: upload, queue position, iterations, end."""

from __future__ import annotations

import io

from client.progress import ProgressLine


def test_progress_line_states_rewrite_one_line():
    out = io.StringIO()
    line = ProgressLine(None, out)
    line.uploading(512, 3 * 1024 * 1024)
    line.uploading(3 * 1024 * 1024, 3 * 1024 * 1024)
    line.job_id = "abc"
    line.update({"type": "queued", "position": 2})
    line.update({"type": "queued", "position": 0})
    line.update({"type": "iteration", "iteration": 4, "cost": 1234.5})
    line.update({"type": "points", "iteration": 4})
    line.update({"type": "end", "status": "cancelled"})
    line.close()
    frames = [f.rstrip() for f in out.getvalue().split("\r") if f]
    states = [f.rsplit(", elapsed", 1)[0] for f in frames]
    assert states == ["uploading 512 B of 3.0 MiB (0 %)", "uploading 3.0 MiB of 3.0 MiB (100 %)",
                      "job abc, queued (2 ahead)", "job abc, queued (next to run)",
                      "job abc, iteration 4, cost 1.234500e+03", "job abc, cancelled"]
    assert out.getvalue().endswith("\n") and out.getvalue().count("\n") == 1
    line.uploading(2048, None)
    assert out.getvalue().rsplit("\r", 1)[-1].startswith("job abc, uploading 2.0 KiB, elapsed")
