"""The message rates a recorded firmware sent unasked: ``tests/data/firmware-streams/``.

Reads a recording of ``shared/real-firmware`` (a gzipped tlog) and writes, for the
autopilot's own messages (system 1, component 1), each message id with its name, count
and mean rate over the recording. ``tests/test_link_hotpath.py`` checks the bridge's
stream requests against it (everything PX4 sends that the bridge does not read is
turned off on connect).

    python benchmarks/extract_streams.py ../shared/real-firmware/px4-sih-boot-and-steps.tlog.gz \\
        tests/data/firmware-streams/px4.json
"""

from __future__ import annotations

import gzip
import json
import shutil
import sys
import tempfile
from collections import Counter
from pathlib import Path

from pymavlink import mavutil


def rates(path: Path) -> dict:
    with tempfile.NamedTemporaryFile(suffix=".tlog") as tmp:
        with gzip.open(path) as f:
            shutil.copyfileobj(f, tmp)
        tmp.flush()
        log = mavutil.mavlink_connection(tmp.name, dialect="ardupilotmega")
        counts: Counter = Counter()
        names: dict[int, str] = {}
        first = last = None
        while (m := log.recv_match()) is not None:
            if m.get_srcSystem() != 1 or m.get_srcComponent() != 1 or m.get_type() == "BAD_DATA":
                continue
            counts[m.get_msgId()] += 1
            names[m.get_msgId()] = m.get_type()
            first = m._timestamp if first is None else first
            last = m._timestamp
    span = last - first
    return {
        "source": path.name,
        "seconds": round(span, 1),
        "messages": [
            {"id": i, "name": names[i], "count": k, "rate_hz": round(k / span, 2)}
            for i, k in counts.most_common()
        ],
    }


def main() -> None:
    src, out = Path(sys.argv[1]), Path(sys.argv[2])
    out.write_text(json.dumps(rates(src), indent=1) + "\n")
    print(f"{out}: {len(rates(src)['messages'])} message ids")


if __name__ == "__main__":
    main()
