"""One take, run on a Dask worker.

This module is the only code a worker runs, and it imports nothing but the standard library,
so a farm's workers need only Python, `distributed`, and this file: `mab_farm.cli` uploads it
to the cluster (`Client.upload_file`) when it is pointed at an existing scheduler.

`run_take(spec)` repairs one input file and returns a plain dict (the take's report entry). A
take that fails (a damaged file, a tool that exits non-zero) returns status "failed" with the
reason; it does not raise, so Dask's retries are kept for what they are for: a worker lost
mid-take, after which the scheduler hands the take to another worker and it starts again.

Writes are atomic: the tool writes under a temporary name in the output's own folder (one
name per attempt, so an attempt still running on a lost worker cannot collide with its
retry), then the take's manifest record is renamed into place, then the output. A run killed
at any point leaves either the old output, or the new one, never half a file; a record whose
output checksum does not match the file on disk makes the next run redo the take.
"""

import hashlib
import json
import os
import re
import select
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid

TMP_MARK = ".mabfarm-tmp-"


def sha256_file(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _worker_address():
    try:
        from distributed import get_worker

        return get_worker().address
    except Exception:  # not on a Dask worker (a direct call)
        return None


def _tmp_name(final, tag):
    folder, name = os.path.split(final)
    stem, ext = os.path.splitext(name)
    return os.path.join(folder, f".{stem}{TMP_MARK}{tag}{ext}")


def _write_json_atomic(path, doc):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = _tmp_name(path, uuid.uuid4().hex[:12])
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _log(path, text):
    with open(path, "a") as f:
        f.write(text)
        if not text.endswith("\n"):
            f.write("\n")


def _tail(text, n=4000):
    return text if len(text) <= n else "..." + text[-n:]


def _last_error_line(stderr, stdout=""):
    for text in (stderr, stdout):
        lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
        if lines:
            return lines[-1]
    return "no output"


def _frames_in(ranges_lists):
    frames = set()
    for r in ranges_lists:
        frames.update(range(int(r["frame_start"]), int(r["frame_end"]) + 1))
    return len(frames)


def summarise_mab_report(rep):
    """The farm's per-take fields from `mab repair --report` JSON."""
    repair = rep.get("repair", {})
    bones = []
    spans = []
    for b in repair.get("bones", []):
        bones.append({k: b.get(k) for k in ("bone", "frames_filled", "mean_mm", "max_mm",
                                             "mean_percent", "max_percent", "reference_mm")})
        spans.extend(b.get("ranges", []))
    return {
        "ranges": rep.get("ranges", []),
        "frames_filled": _frames_in(spans),
        "filled_samples": repair.get("filled_samples"),
        "bone_lengths": bones,
        "unmapped": repair.get("unmapped", []),
        "joint_map": repair.get("joint_map"),
    }


def summarise_batch_take(entry):
    """The farm's per-take fields from one take of the add-on's batch.py report."""
    bones = [{k: b.get(k) for k in ("bone", "frames_filled", "mean_mm", "max_mm",
                                    "mean_percent", "max_percent", "reference_mm")}
             for b in entry.get("bone_lengths", [])]
    return {
        "take": entry.get("take"),
        "ranges": entry.get("ranges", []),
        "frames_filled": entry.get("frames_filled", 0),
        "bone_lengths": bones,
        "unmapped": entry.get("unmapped", []),
    }


def _die_with_worker(cmd):
    """The command, so that it is killed when the thread waiting on it goes (a worker process
    killed mid-take): util-linux's setpriv sets the parent-death signal and execs it. Without
    setpriv a lost worker's tool runs on to its end, writing only its own temporary name."""
    setpriv = shutil.which("setpriv")
    if setpriv and sys.platform.startswith("linux"):
        return [setpriv, "--pdeathsig", "KILL", "--", *cmd]
    return cmd


def _run(cmd, env, timeout, log_path):
    _log(log_path, "$ " + " ".join(cmd))
    try:
        proc = subprocess.run(_die_with_worker(cmd), capture_output=True, text=True, env=env, timeout=timeout,
                              stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired as exc:
        _log(log_path, f"timed out after {timeout} s")
        out = exc.stdout.decode(errors="replace") if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        return None, out, f"timed out after {timeout} s"
    _log(log_path, "--- stdout\n" + proc.stdout + "--- stderr\n" + proc.stderr
         + f"--- exit status {proc.returncode}")
    return proc.returncode, proc.stdout, proc.stderr


class _BatchTool:
    """One `mab batch` process kept by a worker thread for all its takes: the start and the
    model load are paid once per worker, not once per take. Each take is one JSON line in
    (the arguments `mab` would get), one JSON line back; the files it writes are those of
    `mab repair` alone, through the same code. The tool dies with its worker (setpriv's
    parent-death signal); a tool that died, timed out or hung is replaced at the next take."""

    def __init__(self, mab, env):
        self.stderr = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(_die_with_worker([mab, "batch"]), stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self.stderr, env=env)
        self.answered = 0
        self.timed_out = False

    def alive(self):
        return self.proc.poll() is None

    def new_stderr(self):
        self.stderr.flush()
        self.stderr.seek(0)
        text = self.stderr.read().decode(errors="replace")
        self.stderr.seek(0)
        self.stderr.truncate()
        return text

    def close(self):
        if self.alive():
            self.proc.kill()
        self.proc.wait()
        self.stderr.close()

    def run(self, args, timeout):
        """(answer dict or None, stderr text, why None): None when the tool ended or timed out
        (then `timed_out`, and the tool is closed) without answering."""
        try:
            self.proc.stdin.write((json.dumps(args) + "\n").encode())
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            self.proc.wait()
            return None, self.new_stderr(), "the tool had ended before the take was sent"
        fd = self.proc.stdout.fileno()
        deadline = None if timeout is None else time.monotonic() + timeout
        chunks = []
        while True:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            ready, _, _ = select.select([fd], [], [], wait)
            if not ready:
                self.close()
                self.timed_out = True
                return None, "", f"timed out after {timeout} s"
            chunk = os.read(fd, 1 << 16)
            if not chunk:
                self.proc.wait()
                return None, self.new_stderr(), (f"the tool ended (exit status "
                                                 f"{self.proc.returncode}) without answering")
            chunks.append(chunk)
            if chunk.endswith(b"\n"):
                break
        self.answered += 1
        return json.loads(b"".join(chunks)), self.new_stderr(), None


# Per worker thread (a worker may run several takes at once on a --scheduler's cluster):
# the tool of each (binary, extra environment) it has used.
_TOOLS = threading.local()


def _environment(extra):
    """This process's environment with `extra` (a dict) set; None (inherit) without extra."""
    if not extra:
        return None
    env = dict(os.environ)
    env.update(extra)
    return env


def _tool(mab, extra):
    tools = _TOOLS.__dict__.setdefault("by_key", {})
    key = (mab, tuple(sorted((extra or {}).items())))
    tool = tools.get(key)
    if tool is None or not tool.alive():
        if tool is not None:
            tool.close()
        tool = tools[key] = _BatchTool(mab, _environment(extra))
    return tool


# Binaries without `mab batch` (built before it): their takes run one process each.
_NO_BATCH = set()


def _run_batched(cmd, extra_env, timeout, log_path):
    """`cmd` (a `mab repair ...` command) run as one job of this thread's `mab batch`, with
    `extra_env` set, logged as `_run` logs a command: (exit status, stdout, stderr) as the
    command alone gives them."""
    if cmd[0] in _NO_BATCH:
        return _run(cmd, _environment(extra_env), timeout, log_path)
    tool = _tool(cmd[0], extra_env)
    first = tool.answered == 0
    _log(log_path, "$ " + " ".join(cmd) + f"   (as a job of mab batch, pid {tool.proc.pid}, "
                   f"job {tool.answered + 1})")
    answer, stderr, why = tool.run(cmd[1:], timeout)
    if answer is None and first and "unrecognized subcommand" in stderr:
        _NO_BATCH.add(cmd[0])
        _log(log_path, f"{cmd[0]} has no `batch` command: running the take on its own")
        return _run(cmd, _environment(extra_env), timeout, log_path)
    if answer is None and not tool.timed_out:
        # The tool ended without answering: killed from outside, perhaps before the take was
        # even sent (a death not yet reaped looks alive), or by the take itself. Once more on
        # a fresh tool; a take that kills its tool fails the second time.
        _log(log_path, f"{why}\n--- stderr\n{stderr}--- once more, on a new tool")
        tool = _tool(cmd[0], extra_env)
        _log(log_path, f"(mab batch, pid {tool.proc.pid}, job {tool.answered + 1})")
        answer, stderr, why = tool.run(cmd[1:], timeout)
    if answer is None:
        _log(log_path, f"{why}\n--- stderr\n{stderr}")
        return None, "", (stderr.strip() + "\n" if stderr.strip() else "") + why
    stdout = answer.get("output", "") if answer.get("ok") else ""
    err = stderr + ("" if answer.get("ok") else "mab: " + answer.get("error", "") + "\n")
    rc = 0 if answer.get("ok") else 1
    _log(log_path, "--- stdout\n" + stdout + "--- stderr\n" + err
         + f"--- exit status {rc} ({answer.get('seconds', 0):.3f} s in the tool)")
    return rc, stdout, err


def _repair_mab(spec, entry, log_path):
    out = spec["outputs"][0]
    tag = uuid.uuid4().hex[:12]
    tmp_out = _tmp_name(out, tag)
    tmp_rep = _tmp_name(out, tag + "-report") + ".json"
    os.makedirs(os.path.dirname(out), exist_ok=True)
    cmd = [spec["mab"], "repair", spec["input"], "--output", tmp_out, "--report", tmp_rep,
           "--method", spec["method"]]
    if spec.get("asf"):
        cmd += ["--asf", spec["asf"]]
    if spec.get("ranges"):
        cmd += ["--ranges", spec["ranges"]]
    else:
        cmd += ["--detect"]
    if spec.get("model"):
        cmd += ["--model", spec["model"]]
    if spec.get("max_gap"):
        cmd += ["--max-gap", str(spec["max_gap"])]
    if spec.get("edge"):
        cmd += ["--edge", spec["edge"]]
    try:
        rc, stdout, stderr = _run_batched(cmd, spec.get("tool_env"), spec.get("timeout"),
                                          log_path)
        if rc != 0:
            entry["error"] = _last_error_line(stderr, stdout)
            if os.path.exists(tmp_out):
                os.remove(tmp_out)
            return None
        with open(tmp_rep) as f:
            rep = json.load(f)
        entry.update(summarise_mab_report(rep))
        # `mab repair` counts the frames it rewrote on its summary line, not in the JSON.
        m = re.search(r"rewritten over (\d+) frames", stdout)
        if m:
            entry["frames_filled"] = int(m.group(1))
        rep["input"] = spec["input"]
        rep["output"] = out
        entry["tool_report"] = rep
        return [(tmp_out, out)]
    finally:
        for p in (tmp_rep,):
            if os.path.exists(p):
                os.remove(p)


def _repair_blend(spec, entry, log_path):
    os.makedirs(spec["tmp_root"], exist_ok=True)
    work = tempfile.mkdtemp(prefix="mabfarm-blend-", dir=spec["tmp_root"])
    try:
        report = os.path.join(work, "report.json")
        outdir = os.path.join(work, "out")
        cmd = [spec["blender"], "-b", "--factory-startup", "--python-exit-code", "1",
               "--python", spec["batch_py"], "--", "--input", spec["input"], "--output", outdir,
               "--report", report, "--method", spec["method"], "--format", "blend"]
        if spec.get("detect"):
            cmd.append("--detect")
        if spec.get("model"):
            cmd += ["--model", spec["model"]]
        if spec.get("max_gap"):
            cmd += ["--max-gap", str(spec["max_gap"])]
        env = _environment({**(spec.get("env_extra") or {}),
                            "BLENDER_USER_RESOURCES": os.path.join(work, "user")})
        rc, stdout, stderr = _run(cmd, env, spec.get("timeout"), log_path)
        if not os.path.isfile(report):
            entry["error"] = "blender wrote no report: " + _last_error_line(stderr, stdout)
            return None
        with open(report) as f:
            rep = json.load(f)
        takes = rep.get("takes", [])
        entry["takes"] = [summarise_batch_take(t) | {"status": t.get("status"),
                                                     "error": t.get("error")} for t in takes]
        bad = [t for t in takes if t.get("status") != "ok"]
        if bad or rc != 0 or not takes:
            first = bad[0] if bad else {}
            why = " ".join(str(first.get("error") or "").split())
            entry["error"] = ((f"take {first['take']}: {why}" if first.get("take") else why)
                              if bad else _last_error_line(stderr, stdout))
            return None
        # One output per armature; a file with one take keeps the input's name.
        moves = []
        outs = []
        stem, _ = os.path.splitext(spec["outputs"][0])
        for t in takes:
            final = spec["outputs"][0] if len(takes) == 1 else f"{stem}.{_safe(t['take'])}.blend"
            if (os.path.exists(final) and final not in spec.get("owned", ())
                    and not spec.get("overwrite")):
                raise RuntimeError(f"{final} exists and is not this farm's output "
                                   "(use --overwrite)")
            tmp = _tmp_name(final, uuid.uuid4().hex[:12])
            os.makedirs(os.path.dirname(final), exist_ok=True)
            shutil.move(t["output"], tmp)
            moves.append((tmp, final))
            outs.append(final)
        entry["outputs"] = outs
        entry["ranges"] = [r for t in entry["takes"] for r in t["ranges"]]
        entry["frames_filled"] = sum(t["frames_filled"] or 0 for t in entry["takes"])
        entry["bone_lengths"] = [b for t in entry["takes"] for b in t["bone_lengths"]]
        entry["blender"] = rep.get("blender")
        entry["method_used"] = rep.get("method_used")
        return moves
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _safe(name):
    keep = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name)).strip("._")
    return keep or "take"


def run_take(spec):
    """Repair one input file as `spec` says (built by mab_farm.plan); returns its entry."""
    t0 = time.perf_counter()
    log_path = spec["log"]
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    worker = _worker_address()
    entry = {
        "input": spec["input"],
        "rel": spec["rel"],
        "kind": spec["kind"],
        "method": spec["method"],
        "key": spec["key"],
        "status": "failed",
        "outputs": list(spec["outputs"]),
        "log": log_path,
        "worker": worker,
        "host": socket.gethostname(),
        "pid": os.getpid(),
    }
    _log(log_path, f"start {time.strftime('%Y-%m-%dT%H:%M:%S')} host={entry['host']} "
                   f"pid={entry['pid']} worker={worker} key={spec['key']}")
    moves = None
    try:
        if spec["kind"] == "blend":
            moves = _repair_blend(spec, entry, log_path)
        else:
            moves = _repair_mab(spec, entry, log_path)
        if moves:
            sums = {final: sha256_file(tmp) for tmp, final in moves}
            entry["output_sha256"] = sums
            entry["status"] = "ok"
            entry["seconds"] = time.perf_counter() - t0
            record = {"key": spec["key"], "input": spec["input"], "rel": spec["rel"],
                      "outputs": sums, "finished": time.time(), "worker": worker,
                      "entry": {k: v for k, v in entry.items() if k != "tool_report"}}
            tool_report = entry.pop("tool_report", None)
            if tool_report is not None:
                _write_json_atomic(spec["tool_report"], tool_report)
                entry["tool_report"] = spec["tool_report"]
            # The record first: it names the outputs as this farm's, so a run killed between
            # the renames redoes the take instead of refusing to replace a file it wrote.
            _write_json_atomic(spec["record"], record)
            for tmp, final in moves:
                os.makedirs(os.path.dirname(final), exist_ok=True)
                os.replace(tmp, final)
            moves = None
    except Exception as exc:  # noqa: BLE001 - one take's surprise is its own failure
        entry["status"] = "failed"
        entry["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        for tmp, _ in moves or []:
            if os.path.exists(tmp):
                os.remove(tmp)
    entry["seconds"] = time.perf_counter() - t0
    _log(log_path, f"end status={entry['status']} seconds={entry['seconds']:.3f}"
                   + (f" error={entry['error']}" if entry.get("error") else ""))
    return entry
