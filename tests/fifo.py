"""Whether this process may run a thread under SCHED_FIFO (the tests that check priorities need it)."""
import threading

from drivers.cia402.realtime import demote_current_thread, promote_current_thread


def fifo_permitted() -> bool:
    """True when a thread of this process can be put under SCHED_FIFO (probed on a thread of its own)."""
    ok: list[bool] = []

    def probe() -> None:
        ok.append(promote_current_thread(1))
        demote_current_thread()

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return ok == [True]
