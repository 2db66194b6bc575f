"""``cabbage lidar ...`` and ``cabbage bench lidar`` (imports stay inside the commands)."""

from __future__ import annotations

import argparse

from shared.argtypes import host_port, ipv4, port, seconds, seconds_or_zero
from shared.cli import CommandError


def _cmd_virtual(args: argparse.Namespace) -> int:
    import errno
    import threading
    import time

    from shared import blas
    from shared.signals import SignalWatch

    from .protocol import StatusCode
    from .virtual import VirtualConfig, VirtualMid40

    # it runs as a service of the sim stack, casting rays at 100,000 points/s: its BLAS as theirs
    blas.limit_threads(blas.threads_from_env())
    status = 0
    if args.status:
        try:
            fields = {k: int(v) for k, v in (kv.split("=", 1) for kv in args.status.split(","))}
            status = StatusCode.build(**fields).raw
        except (ValueError, TypeError, KeyError) as exc:
            raise CommandError(f"--status {args.status!r}: want NAME=INT,... e.g. dirty_warn=1 ({exc})") from exc
    cfg = VirtualConfig(broadcast_code=args.code, ip=args.ip, cmd_port=args.cmd_port, discovery_addr=args.discovery,
                        clock_offset_ns=int(args.offset_s * 1e9), clock_skew_ppm=args.skew_ppm,
                        data_type=args.data_type, status_code=status)
    source = None
    if args.scene:
        # the field simulator's scene (another service's module, imported only when asked for)
        from services.sim.camera import open_point_source

        source = open_point_source(args.scene)
    try:
        dev = VirtualMid40(cfg, source)
    except OSError as exc:
        why = exc.strerror or str(exc)
        hint = ("another sensor or virtual sensor holds it (compose's mid40-sim listens on 65000); --cmd-port 0 "
                "takes a free one" if exc.errno == errno.EADDRINUSE else "give an address of this host (--ip)")
        raise CommandError(f"cannot bind the virtual sensor to {cfg.ip}:{cfg.cmd_port}: {why}; {hint}") from exc
    stop = threading.Event()
    with SignalWatch.stopping(stop, restore=False), dev:
        from shared.service import freeze_startup_heap

        freeze_startup_heap()  # the scene: a full collection over it would hold the packet stream up
        print(f"virtual Mid-40 {cfg.broadcast_code} on {cfg.ip}:{dev.cmd_port}, broadcasting to "
              f"{cfg.discovery_addr[0]}:{cfg.discovery_addr[1]}", flush=True)
        t_end = time.monotonic() + args.duration if args.duration > 0 else None
        last = time.monotonic()
        while not stop.wait(1.0):
            if args.verbose_counts and time.monotonic() - last >= 5:
                print(dict(dev.counters), flush=True)
                last = time.monotonic()
            if t_end is not None and time.monotonic() >= t_end:
                break
        print(dict(dev.counters), flush=True)
    return 0


def _cmd_record(args: argparse.Namespace) -> int:
    import contextlib
    import os
    import signal
    import sys
    import threading
    import time

    from shared.signals import SignalWatch

    from .driver import DriverConfig, LivoxDriver
    from .lvx import LvxDevice, LvxWriter

    # Before waiting for a sensor: a bad path would otherwise only show once it is connected.
    folder = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(folder):
        raise CommandError(f"{args.out}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise CommandError(f"{args.out}: folder {folder} is not writable")
    if os.path.isdir(args.out):
        raise CommandError(f"{args.out}: is a folder; give a file name (e.g. {os.path.join(args.out, 'rec.lvx')})")
    cfg = DriverConfig(broadcast_code=args.code, device_ip=args.device_ip, discovery_port=args.discovery_port,
                       bind_ip=args.bind_ip, host_ip=args.host_ip, host_cmd_port=args.host_cmd_port,
                       host_data_port=args.host_data_port,
                       names={"broadcast_code": "--code", "device_ip": "--device-ip", "host_ip": "--host-ip",
                              "host_cmd_port": "--host-cmd-port", "host_data_port": "--host-data-port"})
    with LivoxDriver(cfg) as drv:
        if not drv.connected_event.wait(args.connect_timeout):
            print(f"cabbage lidar record: no Livox sensor connected within {args.connect_timeout} s ({drv.state}); "
                  "a Mid-40 already connected to a host (the lidar service, Livox Viewer) stops broadcasting and "
                  "takes no other: stop that first", file=sys.stderr)
            return 1
        done = threading.Event()
        interrupted = threading.Event()

        def _on_sigint(_signum):
            # End the recording like the timer does, so the last frame is written and the file stays
            # readable; the packet loop sees it within its 0.1 s receive timeout.
            interrupted.set()
            done.set()

        timer = threading.Timer(args.seconds, done.set)
        # signal handlers can only be set from the main thread (a test may call this from another)
        main_thread = threading.current_thread() is threading.main_thread()
        t0 = time.monotonic()
        with SignalWatch(_on_sigint, [signal.SIGINT]) if main_thread else contextlib.nullcontext():
            try:
                timer.start()
                with LvxWriter(args.out, [LvxDevice(drv.device_code or "unknown")]) as w:
                    for raw, _ in drv.packets(done):
                        try:
                            w.write(raw)
                        except ValueError:
                            continue  # not a point packet (the pipeline would count it); not recorded
            finally:
                timer.cancel()
    summary = f"{args.out}: {w.packets} packets in {w.frames} frames"
    if interrupted.is_set():
        print(f"cabbage lidar record: interrupted after {time.monotonic() - t0:.1f} s; kept {summary}", file=sys.stderr)
        return 130
    print(summary)
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run

    return run(args)


def register_cli(sub) -> None:
    """``cabbage lidar virtual`` and ``cabbage lidar record``."""
    lidar = sub.add_parser("lidar", help="Livox tools: the virtual Mid-40, .lvx recording")
    lsub = lidar.add_subparsers(dest="lidar_cmd", metavar="WHAT")
    v = lsub.add_parser("virtual", help="run a virtual Livox Mid-40 over real UDP")
    v.add_argument("--code", default="0TFDFCE00502151", help="broadcast code")
    v.add_argument("--ip", type=ipv4, default="127.0.0.1", help="address to bind the sensor to (default: %(default)s)")
    v.add_argument("--cmd-port", type=port, default=65000, help="sensor command port (0: any; default: %(default)s)")
    v.add_argument("--discovery", type=host_port, default=("127.0.0.1", 55000),
                   help="where to send broadcasts, HOST:PORT (default: 127.0.0.1:55000; 255.255.255.255:55000 on a "
                        "real network)")
    v.add_argument("--offset-s", type=float, default=12.345, help="device clock at start, seconds")
    v.add_argument("--skew-ppm", type=float, default=0.0, help="device clock rate error")
    v.add_argument("--data-type", type=int, choices=(0, 1), default=0, help="0 Cartesian, 1 spherical")
    v.add_argument("--status", default="", help="status bits, e.g. dirty_warn=1,system_status=1")
    v.add_argument("--scene", default=None,
                   help="what the rays hit: a sim:// URL of the field simulator (default: ground + boxes)")
    v.add_argument("--duration", type=seconds_or_zero, default=0.0, help="seconds to run (0: until stopped)")
    v.add_argument("--verbose-counts", action="store_true", help="print counters every 5 s")
    v.set_defaults(func=_cmd_virtual)
    r = lsub.add_parser("record", help="record a live sensor into an .lvx file")
    r.add_argument("out", help="output .lvx path")
    r.add_argument("--seconds", type=seconds, default=10.0,
                   help="how long to record; Ctrl-C ends it early and keeps what was recorded (default: %(default)s)")
    r.add_argument("--code", default=None, help="broadcast code of the sensor")
    r.add_argument("--device-ip", type=ipv4, default=None, help="sensor address (skips discovery)")
    r.add_argument("--discovery-port", type=port, default=55000,
                   help="UDP port the sensor broadcasts to (default: %(default)s)")
    r.add_argument("--bind-ip", type=ipv4, default="0.0.0.0", help="local address to listen on (default: %(default)s)")
    r.add_argument("--host-ip", type=ipv4, default=None,
                   help="the host address the sensor is told to send to (default: the one that routes to it)")
    r.add_argument("--host-cmd-port", type=port, default=0,
                   help="the host's command port the sensor answers (default 0: a free one; fix it behind a firewall)")
    r.add_argument("--host-data-port", type=port, default=0,
                   help="the host's data port the points come to (default 0: a free one; fix it behind a firewall)")
    r.add_argument("--connect-timeout", type=seconds, default=10.0,
                   help="seconds to wait for the sensor to connect (default: %(default)s)")
    r.set_defaults(func=_cmd_record)
    lidar.set_defaults(func=lambda a: (lidar.print_help(), 2)[1])


def register_bench(bench_sub) -> None:
    """``cabbage bench lidar``."""
    b = bench_sub.add_parser("lidar", help="decode+assembly points/s, clock accuracy, a sustained live stream")
    b.add_argument("--packets", type=int, default=10_000, help="packets in the throughput run")
    b.add_argument("--repeats", "--repeat", type=int, default=5, help="repeats (the median is reported)")
    b.add_argument("--seconds", type=float, default=15.0, help="length of the sustained stream")
    b.add_argument("--no-stream", action="store_true", help="skip the sustained-stream part")
    b.set_defaults(func=_cmd_bench)
