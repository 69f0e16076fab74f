"""``edge doctor``'s real-time section: SCHED_FIFO tried on a short-lived thread, the rtprio and
memlock limits, PREEMPT_RT, isolated CPUs.
"""

from __future__ import annotations

import os
import platform
import sys
import threading
from typing import Iterator

from edge.doctor.base import OK, WARN, Check, DoctorBase


class RealtimeChecks(DoctorBase):
    """The ``realtime`` section."""

    @staticmethod
    def try_sched_fifo(priority: int = 1) -> tuple[bool, str]:
        """Try SCHED_FIFO on a short-lived thread (Linux: pid 0 is the calling thread); nothing else changes."""
        if not hasattr(os, "sched_setscheduler"):
            return False, f"this platform ({sys.platform}) has no sched_setscheduler"
        result: list[tuple[bool, str]] = []

        def attempt() -> None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            except PermissionError:
                result.append((False, "permission denied"))
                return
            except OSError as exc:
                result.append((False, str(exc)))
                return
            try:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass  # the thread ends now anyway
            result.append((True, "allowed"))

        t = threading.Thread(target=attempt, name="edge-doctor-fifo", daemon=True)
        t.start()
        t.join(5.0)
        return result[0] if result else (False, "the test thread did not finish")

    def check_realtime(self) -> Iterator[Check]:
        s = "realtime"
        import resource

        uid = os.geteuid()
        allowed, why = self.try_sched_fifo()
        if hasattr(os, "sched_get_priority_max"):
            span = f"priorities {os.sched_get_priority_min(os.SCHED_FIFO)}..{os.sched_get_priority_max(os.SCHED_FIFO)}"
        else:  # pragma: no cover - not Linux
            span = "no priorities"
        user = self._user()[0]
        if allowed:
            yield Check(s, "sched_fifo", OK, f"SCHED_FIFO allowed ({span}); the control loop can run real-time")
        else:
            yield Check(s, "sched_fifo", WARN,
                        f"SCHED_FIFO refused: {why}; the control loop will run at normal priority",
                        "echo '@realtime - rtprio 90' | sudo tee /etc/security/limits.d/99-realtime.conf; "
                        "sudo groupadd -f realtime; "
                        f"sudo usermod -aG realtime {user}; log in again (or: sudo setcap cap_sys_nice+ep "
                        f"$(readlink -f {sys.executable}))")
        soft, hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
        fmt = lambda v: "unlimited" if v == resource.RLIM_INFINITY else str(v)  # noqa: E731
        if uid == 0 or soft > 0:
            yield Check(s, "rtprio limit", OK, f"soft {fmt(soft)}, hard {fmt(hard)}"
                        + (" (root is not bound by it)" if uid == 0 else ""))
        else:
            yield Check(s, "rtprio limit", WARN,
                        f"soft {fmt(soft)}, hard {fmt(hard)}: an unprivileged SCHED_FIFO needs rtprio > 0",
                        "see sched_fifo's fix (limits.d rtprio 90)")
        soft, hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        mib = lambda v: "unlimited" if v == resource.RLIM_INFINITY else f"{v / 2**20:g} MiB"  # noqa: E731
        enough = soft == resource.RLIM_INFINITY or soft >= 256 * 2**20
        if uid == 0 or enough:
            yield Check(s, "memlock limit", OK, f"soft {mib(soft)}, hard {mib(hard)}"
                        + (" (root may lock beyond it)" if uid == 0 and not enough else ""))
        else:
            yield Check(s, "memlock limit", WARN,
                        f"soft {mib(soft)}, hard {mib(hard)}: mlockall() of a process with a model loaded "
                        "will fail, so page faults can stall cycles",
                        "add '@realtime - memlock unlimited' to /etc/security/limits.d/99-realtime.conf")
        rt_flag = self.read("/sys/kernel/realtime")
        version = platform.version() if self.live else (self.read("/proc/sys/kernel/version") or "")
        if rt_flag == "1" or "PREEMPT_RT" in version:
            yield Check(s, "kernel", OK, f"PREEMPT_RT kernel ({version.strip()[:60]})")
        elif "PREEMPT" in version:
            yield Check(s, "kernel", WARN,
                        f"preemptible but not PREEMPT_RT ({version.strip()[:60]}): fine for 50-100 Hz loops "
                        "with SCHED_FIFO, worst-case latency in the hundreds of µs",
                        "for tighter deadlines boot a PREEMPT_RT kernel (CONFIG_PREEMPT_RT, mainline since 6.12)")
        else:
            yield Check(s, "kernel", WARN,
                        f"not a preemptible kernel ({version.strip()[:60] or 'unknown'}): latency spikes of "
                        "milliseconds are possible",
                        "use a PREEMPT or PREEMPT_RT kernel")
        isolated = self.read("/sys/devices/system/cpu/isolated")
        yield Check(s, "isolated cpus", OK, f"CPUs {isolated} are isolated for the control loop" if isolated else
                    "none (optional: isolcpus=3 in cmdline.txt keeps one core for the control loop; pin it with "
                    "RealtimeOptions(cpus={3}))")

