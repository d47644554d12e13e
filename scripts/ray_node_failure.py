"""Lose a Ray worker node in the middle of an evaluation: no episode may be lost or doubled.

It starts a two-node Ray cluster on this machine: a head node (``ray start --head
--block``) and a worker node (``ray start --address 127.0.0.1:PORT --block``), each in
its own process group, with ports of their own and a temp folder of their own. (Ray on
Linux registers every node under the machine's own address even when told 127.0.0.1, and
its servers listen on all interfaces; the traffic still never leaves the machine.)
It runs the teacher on ``--episodes`` seeds with
``RayRunner(address=...)`` into ``--out``, and as soon as the worker node is driving
``--kill-at`` episodes (one per CPU by default), it kills the worker node's whole process
group with SIGKILL.
Ray reruns the episodes the lost node was driving on the head node. The script then checks
the episode log: every seed exactly once. If the run stopped instead (Ray gave up on a
task), it resumes once into the same folder and checks again. Both nodes are stopped at
the end; nothing else on the machine is touched (its own ports and temp folder).

    pip install 'dilu[ray]'
    .venv/bin/python scripts/ray_node_failure.py [--episodes 12] [--out DIR]

It exits 0 when every episode is recorded exactly once, 1 otherwise. The output of a run
is in docs/evaluation.md (Runners).
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

from dilu._io import atomic_write_text
from dilu.build import build_agent
from dilu.config import HighwaySetting
from dilu.eval import AgentSpec, evaluate
from dilu.eval.report import EpisodeRecord
from dilu.eval.runner import RayRunner
from dilu.policy import Policy

# highway-fast-v0 with its light traffic: an episode of the teacher takes seconds.
SETTING = HighwaySetting(
    name="lane-4-density-2-fast",
    env_id="highway-fast-v0",
    lanes=4,
    density=2.0,
    vehicles_count=20,
    simulation_frequency=5,
)
TEACHER = AgentSpec(name="teacher", kind="teacher")


@dataclass(frozen=True)
class TracedTeacher:
    """Builds the teacher, first noting which node and process this attempt runs on."""

    attempts: str

    def __call__(self) -> Policy:
        """Note the attempt, then build the driver."""
        import ray

        note = {"node": ray.get_runtime_context().get_node_id(), "pid": os.getpid()}
        # Written aside and renamed, so a reader never sees half a note.
        atomic_write_text(Path(self.attempts, f"{uuid.uuid4().hex}.json"), json.dumps(note))
        return build_agent(TEACHER)


def _free_port() -> int:
    with closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ports(*names: str) -> list[str]:
    flags = []
    for name in names:
        flags += [f"--{name}", str(_free_port())]
    return flags


def _start_node(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    """``ray start ... --block`` in a process group of its own, so it can be killed whole."""
    ray_cli = Path(sys.executable).with_name("ray")
    with open(log, "wb") as out:
        return subprocess.Popen(
            [str(ray_cli), "start", "--block", "--disable-usage-stats", *args],
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )


def _stop_group(node: subprocess.Popen[bytes], sig: int = signal.SIGTERM) -> None:
    try:
        os.killpg(node.pid, sig)
    except ProcessLookupError:
        return
    try:
        node.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(node.pid, signal.SIGKILL)
        node.wait(timeout=10)


def _alive_nodes() -> list[dict[str, object]]:
    import ray

    nodes: list[dict[str, object]] = ray.nodes()  # type: ignore[no-untyped-call]
    return [n for n in nodes if n["Alive"]]


def _wait(condition: object, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():  # type: ignore[operator]
            return
        time.sleep(0.5)
    raise SystemExit(f"timed out after {timeout:.0f} s waiting for {what}")


def main() -> int:
    """Run the experiment; return 0 when every episode is recorded exactly once."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=12, help="seeds to evaluate")
    parser.add_argument(
        "--kill-at", type=int, default=2, help="episodes begun on the worker node before the kill"
    )
    parser.add_argument("--out", default=None, help="results folder (default: a temp folder)")
    args = parser.parse_args()

    import ray

    work = Path(tempfile.mkdtemp(prefix="dilu-ray-", dir="/tmp"))  # short: Ray's socket paths
    out = Path(args.out) if args.out else work / "eval"
    attempts = work / "attempts"
    attempts.mkdir()
    port = _free_port()
    address = f"127.0.0.1:{port}"
    common = ["--temp-dir", str(work / "ray")]
    agent_ports = ("dashboard-agent-listen-port", "dashboard-agent-grpc-port")
    metrics = ("metrics-export-port", "runtime-env-agent-port")
    started = time.monotonic()

    def say(text: str) -> None:
        print(f"[{time.monotonic() - started:5.1f} s] {text}", flush=True)

    head = _start_node(
        [
            "--head",
            "--port",
            str(port),
            "--num-cpus",
            "1",
            "--include-dashboard",
            "false",
            *_ports("ray-client-server-port", "node-manager-port", "object-manager-port"),
            *_ports(*agent_ports, *metrics),
            *common,
        ],
        work / "head.log",
    )
    worker: subprocess.Popen[bytes] | None = None
    try:
        _wait(lambda: _connect(ray, address), 120, f"the head node at {address}")
        head_id = ray.get_runtime_context().get_node_id()
        say(f"head node up at {address} (1 CPU); this driver is attached to it")
        worker = _start_node(
            [
                "--address",
                address,
                "--num-cpus",
                "2",
                *_ports("node-manager-port", "object-manager-port"),
                *_ports(*agent_ports, *metrics),
                *common,
            ],
            work / "worker.log",
        )
        _wait(lambda: len(_alive_nodes()) == 2, 120, "the worker node to join")
        worker_id = next(str(n["NodeID"]) for n in _alive_nodes() if n["NodeID"] != head_id)
        where = sorted(f"{n['NodeManagerAddress']}:{n['NodeManagerPort']}" for n in _alive_nodes())
        say(f"worker node joined (2 CPUs, process group {worker.pid}); raylets at {where}")

        seeds = list(range(1000, 1000 + args.episodes))
        received = 0
        killed = threading.Event()

        def kill_when_busy() -> None:
            while not killed.is_set():
                begun = _attempts(attempts, worker_id)
                if len(begun) >= args.kill_at and worker is not None:
                    os.killpg(worker.pid, signal.SIGKILL)
                    killed.set()
                    say(
                        f"killed the worker node (SIGKILL to process group {worker.pid}) while "
                        f"it drove {len(begun)} episodes, after {received} of {len(seeds)} records"
                    )
                time.sleep(0.1)

        def on_record(record: EpisodeRecord) -> None:
            nonlocal received
            received += 1
            say(f"record {received}: seed {record.seed}, {record.outcome.value}")

        watcher = threading.Thread(target=kill_when_busy, daemon=True)
        watcher.start()
        agents = {"teacher": TracedTeacher(str(attempts))}
        runner = RayRunner(address=address)
        runs = 0
        for runs in (1, 2):
            try:
                evaluate(agents, SETTING, seeds, runner=runner, output=out, progress=on_record)
                break
            except Exception as exc:  # noqa: BLE001 - reported, then resumed once
                say(f"run {runs} stopped: {type(exc).__name__}: {exc}".splitlines()[0])
                if runs == 2:
                    raise
        killed.set()
        watcher.join()
        lines = _logged_seeds(out)
        counts = Counter(lines)
        on_worker, on_head = _attempts(attempts, worker_id), _attempts(attempts, head_id)
        say(
            f"{len(counts)} of {len(seeds)} seeds recorded, each {sorted(set(counts.values()))} "
            f"time(s), in {runs} run(s); {len(lines)} records in the episode log"
        )
        say(
            f"attempts: {len(on_worker) + len(on_head)} for {len(seeds)} episodes "
            f"({len(on_worker)} on the worker node, {len(on_head)} on the head node)"
        )
        left = [pid for pid in on_worker if _running(pid)]
        say(f"processes of the lost node still running: {left or 'none'}")
        exact = sorted(counts) == seeds and set(counts.values()) == {1}
        say("every episode recorded exactly once" if exact else "FAILED: episodes lost or doubled")
        return 0 if exact and not left else 1
    finally:
        if ray.is_initialized():
            ray.shutdown()
        if worker is not None:
            _stop_group(worker, signal.SIGKILL)
        _stop_group(head)
        if args.out is None:
            shutil.rmtree(work, ignore_errors=True)
        else:
            shutil.rmtree(work / "ray", ignore_errors=True)


def _connect(ray: object, address: str) -> bool:
    try:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)  # type: ignore[attr-defined]
    except ConnectionError:
        return False
    return True


def _logged_seeds(out: Path) -> list[int]:
    """The seed of every record in the evaluation's episode log, repeats kept."""
    for name in ("episodes.jsonl.gz", "episodes.jsonl"):  # compressed, or an older folder's
        path = out / name
        if path.exists():
            with (gzip.open if name.endswith(".gz") else open)(path, "rt", encoding="utf-8") as f:
                return [int(json.loads(line)["seed"]) for line in f if line.strip()]
    return []


def _attempts(attempts: Path, node: str) -> list[int]:
    """The worker pids of the attempts begun on ``node``."""
    notes = [json.loads(p.read_text()) for p in attempts.glob("*.json")]
    return [int(n["pid"]) for n in notes if n["node"] == node]


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


if __name__ == "__main__":
    sys.exit(main())
