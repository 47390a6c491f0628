"""An abnormal end of `swarm-run` (the router or the server killed mid-run) leaves a record that
holds every physics frame the server stepped and says why the run ended (``aborted``) in
server.json and the summary."""

from __future__ import annotations

import json
import os
import signal

import pytest

from swarm_runtime.record import load_record
from test_runtime_support import swarm  # noqa: F401  (fixture)


@pytest.mark.parametrize("victim, said", [("router", "the Zenoh router exited unexpectedly"),
                                          ("server", "the server exited with code")])
def test_a_run_cut_short_keeps_every_stepped_frame_and_records_why(swarm, victim, said):
    run = swarm(victim, "--robots", "5", "--faults", "clean", "--steps", "400")
    pids = run.pids()
    run.wait_for(run.saved_steps, what="10 model steps")
    os.kill(pids[victim], signal.SIGINT if victim == "server" else signal.SIGKILL)
    rc, _, err = run.finish(60)
    assert rc == 1 and "Traceback" not in err
    server = json.loads((run.out / "server.json").read_text())
    assert server["aborted"].startswith(said)
    # the server's own account follows (stopped, or left without live robots: that is timing)
    assert "at episode 0, step" in server["aborted"]
    summary = run.summary()
    assert summary["aborted"] == server["aborted"] and summary["repeatable"] is False
    frames = load_record(run.out).episodes[0]["positions"].shape[0]
    config = json.loads((run.out / "config.json").read_text())
    assert frames == server["ticks"] // config["ticks_per_step"] + 1 >= 11  # the reset frame + each step
