"""The worker side's `mab batch` tool (mab_farm.task), on the real `mab` binary and real takes,
without a cluster: one tool serves a thread's takes; a tool that died, timed out or never
had `batch` is replaced or bypassed, and every output is what a lone `mab repair` writes."""

import os
import signal
import subprocess
import threading

from mab_farm import task

from test_farm import MAB, data, direct_repair


def spec_for(tmp_path, take, name, **extra):
    return {"mab": MAB, "input": data(f"cmu/bvh/{take}"), "outputs": [str(tmp_path / name)],
            "method": "spline", "edge": None, "max_gap": 0, **extra}


def repair(tmp_path, take, name, **extra):
    """(entry, moves) of one take through task._repair_mab, its log beside the output."""
    entry = {}
    moves = task._repair_mab(spec_for(tmp_path, take, name, **extra), entry,
                             str(tmp_path / (name + ".log")))
    return entry, moves


def finish(moves):
    for tmp, final in moves:
        os.replace(tmp, final)


def tool_pid():
    tools = task._TOOLS.__dict__.get("by_key", {})
    (tool,) = [t for (mab, _), t in tools.items() if mab == MAB]
    return tool.proc.pid


def test_one_tool_for_a_threads_takes_and_a_new_one_when_it_died(tmp_path):
    take, want_args = "39_05_1.bvh", ["--detect", "--method", "spline"]
    want = direct_repair(data(f"cmu/bvh/{take}"), str(tmp_path / "direct.bvh"), *want_args)
    entry, moves = repair(tmp_path, take, "a.bvh")
    assert moves and not entry.get("error"), entry
    finish(moves)
    first = tool_pid()
    entry, moves = repair(tmp_path, take, "b.bvh")
    finish(moves)
    assert tool_pid() == first  # the same process served the second take
    assert "job 2" in (tmp_path / "b.bvh.log").read_text()
    assert (tmp_path / "a.bvh").read_bytes() == want == (tmp_path / "b.bvh").read_bytes()

    # Killed between takes (an OOM killer, a user): the next take starts a new tool.
    os.kill(first, signal.SIGKILL)
    entry, moves = repair(tmp_path, take, "c.bvh")
    assert moves, entry
    finish(moves)
    assert tool_pid() != first
    assert (tmp_path / "c.bvh").read_bytes() == want

    # A take that fails in the tool fails alone, with mab's message; the tool goes on.
    before = tool_pid()
    entry, moves = repair(tmp_path, take, "d.bvh", ranges=str(tmp_path / "nope.json"))
    assert moves is None and "nope.json" in entry["error"], entry
    assert tool_pid() == before
    assert not any(".mabfarm-tmp-" in n for n in os.listdir(tmp_path))

    # Other threads (a worker with several) get tools of their own.
    pids = []
    t = threading.Thread(target=lambda: (repair(tmp_path, take, "e.bvh"),
                                         pids.append(tool_pid())))
    t.start()
    t.join()
    assert pids and pids[0] != before


def test_a_take_over_its_time_fails_and_the_next_gets_a_fresh_tool(tmp_path):
    entry, moves = repair(tmp_path, "131_01.bvh", "slow.bvh", timeout=0.001)
    assert moves is None and "timed out" in entry["error"], entry
    entry, moves = repair(tmp_path, "39_05_1.bvh", "next.bvh")
    assert moves and not entry.get("error"), entry


def test_a_mab_without_batch_runs_each_take_alone(tmp_path):
    # A build from before `mab batch`: the same binary behind a wrapper that refuses it as
    # clap does.
    old = tmp_path / "old-mab"
    old.write_text("#!/bin/sh\nif [ \"$1\" = batch ]; then\n"
                   "  echo \"error: unrecognized subcommand 'batch'\" >&2; exit 2\nfi\n"
                   f"exec {MAB} \"$@\"\n")
    old.chmod(0o755)
    for name in ("x.bvh", "y.bvh"):
        entry, moves = repair(tmp_path, "39_05_1.bvh", name, mab=str(old))
        assert moves and not entry.get("error"), entry
        finish(moves)
    assert str(old) in task._NO_BATCH
    assert "has no `batch` command" in (tmp_path / "x.bvh.log").read_text()
    want = subprocess.run([MAB, "repair", data("cmu/bvh/39_05_1.bvh"), "--detect",
                           "--method", "spline", "--output", str(tmp_path / "w.bvh")],
                          capture_output=True, check=True)
    assert want.returncode == 0
    assert (tmp_path / "y.bvh").read_bytes() == (tmp_path / "w.bvh").read_bytes()
