"""One bare Zenoh peer on hobs's session config, for the host-cut test of ``test_hosts``:
``python -m tests.linger_peer ROLE LISTEN CONNECT SECONDS``.

``talker`` puts a small message on ``t/talk`` every 10 ms; ``sink`` declares the token
``t/sink/<pid>`` and subscribes to ``t/big``; ``hearer`` subscribes to ``t/talk`` and puts
64 kB on ``t/big`` every 10 ms (dropped rather than blocking when a link is congested), so
that a link to a sink cut off has data unsent when it closes. The hearer prints ``linked``
once it hears the talker and sees two sinks, goes on for SECONDS, then prints as JSON the
wall time of each turn of a 10 ms ticker thread of its own, which touches no Zenoh
(``turns``), and the turn at which it heard each of the talker's messages (``heard``): its
own timeline, which a loaded machine slows as it slows the hearer. ``-`` for LISTEN or
CONNECT: none.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

import zenoh

from hobs.node import session


def tick(turns: list[float]) -> None:
    while True:
        turns.append(time.time())
        time.sleep(0.01)


def main(role: str, listen: str, connect: str, seconds: float) -> None:
    conf = session.config([] if listen == "-" else [listen], [] if connect == "-" else [connect])
    heard: list[int] = []
    turns: list[float] = []
    sinks: set[str] = set()
    with zenoh.open(conf) as s:
        declared: list[object] = []
        if role == "hearer":
            declared.append(s.declare_subscriber("t/talk", lambda _: heard.append(len(turns))))
            declared.append(
                s.liveliness().declare_subscriber(
                    "t/sink/*", lambda sample: sinks.add(str(sample.key_expr)), history=True
                )
            )
        elif role == "sink":
            declared.append(s.liveliness().declare_token(f"t/sink/{os.getpid()}"))
            declared.append(s.declare_subscriber("t/big", lambda _: None))
        if role == "hearer":
            threading.Thread(target=tick, args=(turns,), daemon=True).start()
        big = b"x" * 65536
        end = time.monotonic() + seconds
        linked = False
        while time.monotonic() < end:
            if role == "talker":
                s.put("t/talk", b"t")
            elif role == "hearer":
                s.put("t/big", big, congestion_control=zenoh.CongestionControl.DROP)
                if not linked and heard and len(sinks) == 2:
                    linked = True
                    end = time.monotonic() + seconds
                    print("linked", flush=True)
            time.sleep(0.01)
    if role == "hearer":
        print(json.dumps({"turns": turns, "heard": heard}), flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4]))
