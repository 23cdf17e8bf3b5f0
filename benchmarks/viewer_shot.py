"""A screenshot of a recording as Rerun's own viewer draws it, opened on its blueprint.

    python benchmarks/viewer_shot.py RRD OUT.png [--timeout 900]

Starts the native viewer of the pinned SDK headless (no window; a software Vulkan
rasterizer will do: Debian's ``mesa-vulkan-drivers``), opens the recording, waits until
the viewer has drawn all of it, and saves what it shows:
the overview tab, every view on the whole run, at the headless viewer's 1920×1080, once
three screenshots two seconds apart are the same (the cursor held on the last sample). This
is the picture a user gets on opening a recording: zoomed out, peaks and all (min/max
aggregation).
"""

from __future__ import annotations

import argparse
import io
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image
from render_views import write_png

from valvebench.viewer import find_rerun
from valvebench.zenoh_run import free_ports


def sim_time_end(client) -> int | None:
    """The newest sim_time the viewer holds of its recordings, in ns."""
    ends = [tl.end for rec in client.get_state().recordings for tl in rec.timelines if tl.name == "sim_time"]
    return max((e for e in ends if e is not None), default=None)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rrd", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--timeout", type=float, default=900.0)
    args = parser.parse_args(argv)
    from rerun.experimental import ViewerClient

    client = ViewerClient.spawn(headless=True, port=free_ports(1)[0], executable_path=find_rerun(),
                                memory_limit="75%", hide_welcome_screen=True)
    try:
        t0 = time.monotonic()
        client.open(str(args.rrd.resolve()))
        end = None
        while end is None:
            if time.monotonic() - t0 > args.timeout:
                raise SystemExit(f"the viewer showed no sim_time after {args.timeout:.0f} s")
            time.sleep(0.5)
            end = sim_time_end(client)
        # the cursor on the last sample, held there; then wait for the picture to stop changing (the viewer
        # knows the timeline's range before it has taken in every chunk)
        client.set_time(timeline="sim_time", duration=np.timedelta64(end, "ns"), play_state="paused")
        previous, same = None, 0
        while same < 3:
            if time.monotonic() - t0 > args.timeout:
                raise SystemExit(f"the viewer was still drawing new data after {args.timeout:.0f} s")
            time.sleep(2.0)
            shot = client.take_screenshot()
            same = same + 1 if shot == previous else 0
            previous = shot
        last = end
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_png(Image.open(io.BytesIO(previous)), args.out)
        print(f"{args.out}: {args.rrd.name} loaded in {time.monotonic() - t0:.0f} s, sim_time to {last * 1e-9:.1f} s")
    finally:
        try:
            client.quit()
        except Exception:  # noqa: BLE001 - it goes with this process anyway
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
