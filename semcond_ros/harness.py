"""Run the localizer node as a subprocess and talk to it from this process (replay, tests, demo).

:class:`LocalizerProcess` starts ``python -m semcond_ros.localizer_node`` in its own namespace with
the loopback DDS environment (:mod:`semcond_ros.dds`), logs to a file, and stops it with SIGTERM.
:class:`RosClient` is an rclpy participant with its own context and a spinning thread, so callbacks
run while the caller publishes.
"""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Mapping

from .dds import apply_dds_env, dds_env

log = logging.getLogger(__name__)


def unique_namespace(prefix: str = "semcond") -> str:
    return f"/{prefix}_{os.getpid()}_{uuid.uuid4().hex[:6]}"


def _param_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return v if v else "''"
    return str(v)


class LocalizerProcess:
    """The localizer node in a subprocess.

    ``namespace`` isolates its topics (``{namespace}/image``, ``{namespace}/pose``, ...) from
    anything else on the ROS domain; ``params`` are ROS parameters (``map`` is always set).
    """

    def __init__(self, map_dir: str | Path, params: Mapping[str, Any] | None = None,
                 namespace: str | None = None, env: Mapping[str, str] | None = None,
                 domain_id: int | None = None, log_path: str | Path | None = None,
                 command: list[str] | None = None) -> None:
        self.map_dir = str(map_dir)
        self.params = dict(params or {})
        self.namespace = namespace or unique_namespace("localizer")
        self.env = dds_env(env, domain_id=domain_id)
        self.env.setdefault("PYTHONUNBUFFERED", "1")
        self.env.setdefault("RCUTILS_COLORIZED_OUTPUT", "0")
        self._temp_log = log_path is None
        if log_path is None:
            fd, name = tempfile.mkstemp(prefix="semcond-localizer-", suffix=".log")
            os.close(fd)
            log_path = name
        self.log_path = Path(log_path)
        self._final_log: str | None = None
        self.command = command or [sys.executable, "-m", "semcond_ros.localizer_node"]
        self.proc: subprocess.Popen | None = None
        self._log_file = None

    def topic(self, name: str) -> str:
        return f"{self.namespace}/{name}"

    @property
    def node_name(self) -> str:
        return f"{self.namespace}/localizer"

    def argv(self) -> list[str]:
        args = [*self.command, "--ros-args", "-r", f"__ns:={self.namespace}", "-p", f"map:={self.map_dir}"]
        for k, v in self.params.items():
            args += ["-p", f"{k}:={_param_value(v)}"]
        return args

    def start(self) -> "LocalizerProcess":
        self._log_file = open(self.log_path, "wb")
        self.proc = subprocess.Popen(self.argv(), env=self.env, stdout=self._log_file, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL)
        log.debug("started localizer pid %d: %s", self.proc.pid, " ".join(self.argv()))
        return self

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 20.0, sig: int = signal.SIGTERM) -> int | None:
        """Ask the node to exit (SIGTERM by default), kill it after ``timeout`` s; returns its exit code."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(sig)
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                log.warning("localizer pid %d did not exit %.0f s after signal %d; killing it",
                            self.proc.pid, timeout, sig)
                self.proc.kill()
                self.proc.wait(timeout=10)
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        if self._temp_log and self.proc.returncode == 0 and self._final_log is None:
            self._final_log = self.log_text()  # a clean run's temporary log is not kept on disk
            self.log_path.unlink(missing_ok=True)
        return self.proc.returncode

    @property
    def log_kept(self) -> bool:
        return self.log_path.exists()

    def rss_bytes(self) -> int:
        """Resident set size of the node process (Linux /proc)."""
        with open(f"/proc/{self.pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
        raise RuntimeError("VmRSS not found")

    def log_text(self) -> str:
        if self._final_log is not None:
            return self._final_log
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def log_tail(self, n: int = 15) -> str:
        return "\n".join(self.log_text().splitlines()[-n:])

    def __enter__(self) -> "LocalizerProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class RosClient:
    """An rclpy node in its own context, spun by a background thread."""

    def __init__(self, name: str = "semcond_client", domain_id: int | None = None) -> None:
        apply_dds_env()  # before the participant exists
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name=f"{name}-spin", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception as err:  # shutdown races
                if not self._stop.is_set():
                    log.debug("spin error: %s", err)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        try:
            self.executor.shutdown(timeout_sec=1)
            self.node.destroy_node()
        finally:
            self.context.try_shutdown()

    def __enter__(self) -> "RosClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_for(self, predicate: Callable[[], bool], timeout: float, poll: float = 0.02,
                 abort: Callable[[], bool] | None = None) -> bool:
        """True once ``predicate()`` holds, False after ``timeout`` s or when ``abort()`` becomes true."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate():
                return True
            if abort is not None and abort():
                return False
            time.sleep(poll)
        return predicate()


def wait_until_ready(client: RosClient, proc: LocalizerProcess, image_publisher: Any,
                     timeout: float = 180.0, outputs: tuple[str, ...] = ("pose", "~/frame_status")) -> None:
    """Block until the node (in ``proc``) subscribes to ``image_publisher``'s topic and publishes its outputs.

    The node creates its subscriptions only after the map is loaded and the warm-up ran, so a match
    means it is ready. Raises RuntimeError when the process exits first or the time runs out.
    """
    node = client.node
    topics = [proc.topic(o) if not o.startswith("~/") else f"{proc.node_name}/{o[2:]}" for o in outputs]

    def ready() -> bool:
        return image_publisher.get_subscription_count() > 0 and all(node.count_publishers(t) > 0 for t in topics)

    ok = client.wait_for(ready, timeout, poll=0.05, abort=lambda: not proc.alive)
    if not ok:
        code = proc.poll()
        if code is not None:
            raise RuntimeError(f"the localizer node exited with code {code} during start-up:\n{proc.log_tail()}")
        raise RuntimeError(f"the localizer node was not ready after {timeout:.0f} s:\n{proc.log_tail()}")
    time.sleep(0.3)  # let the reverse direction of discovery settle
