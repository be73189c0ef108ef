import socket
import time

from edge_agent.systemd import Notifier


def test_notifications_reach_the_socket(tmp_path):
    path = str(tmp_path / "notify")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:
        server.bind(path)
        server.settimeout(2)
        n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
        n.ready()
        assert server.recv(64) == b"READY=1"
        n.heartbeat()
        n.heartbeat()  # within half the interval: not sent again
        assert server.recv(64) == b"WATCHDOG=1"
        time.sleep(0.11)
        n.heartbeat()
        assert server.recv(64) == b"WATCHDOG=1"
        n.stopping()
        assert server.recv(64) == b"STOPPING=1"


def test_a_reader_that_never_reads_does_not_block_the_sender(tmp_path):
    path = str(tmp_path / "full")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:
        server.bind(path)
        n = Notifier({"NOTIFY_SOCKET": path})
        t0 = time.monotonic()
        for _ in range(2000):  # far beyond net.unix.max_dgram_qlen
            n.notify("WATCHDOG=1")
        assert time.monotonic() - t0 < 2.0


def test_abstract_socket_names_and_no_systemd():
    assert Notifier({"NOTIFY_SOCKET": "@/org/x"}).address == "\0/org/x"
    quiet = Notifier({})
    assert not quiet.enabled
    quiet.ready()
    quiet.heartbeat()


def test_record_reports_ready_and_watchdog(tmp_path, host):
    from edge_agent import config as config_mod
    from edge_agent.recorder import Recorder

    path = str(tmp_path / "n")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:
        server.bind(path)
        server.settimeout(5)
        n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "100000"})
        start = time.monotonic_ns()
        cfg = config_mod.parse({
            "store": {"path": str(tmp_path / "n.db")},
            "source": {"plugin": "scripted", "n_frames": 60, "start_ns": start},
            "detector": {"plugin": "truth"}, "estimator": {"plugin": "truth"}}, host,
            base_dir=tmp_path)
        Recorder(cfg, host, on_ready=n.ready, on_tick=n.heartbeat).run()
        got = set()
        server.settimeout(0.5)
        try:
            while True:
                got.add(server.recv(64))
        except socket.timeout:
            pass
        assert {b"READY=1", b"WATCHDOG=1"} <= got
