"""``dilu view``: its options, its refusals, and that ``import dilu`` loads none of it."""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest

import dilu.view
from dilu.cli import main


def test_import_dilu_loads_no_view_dependency():
    code = (
        "import sys, dilu, dilu.cli; heavy = [m for m in ('starlette', 'jinja2', 'uvicorn', "
        "'multipart', 'dilu.view', 'dilu.view.app', 'selenium') if m in sys.modules]; print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_a_missing_extra_names_it():
    code = (
        "import sys; sys.modules['starlette'] = None\n"
        "from dilu.errors import MissingDependencyError\n"
        "try:\n    import dilu.view.app\nexcept MissingDependencyError as exc:\n    print(exc)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "pip install 'dilu[view]'" in out.stdout and "starlette" in out.stdout


def test_bad_paths_and_ports_are_refused(tmp_path, capsys):
    assert main(["view", str(tmp_path / "missing")]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert main(["view", str(tmp_path)]) == 2
    assert "is not a folder dilu view can show" in capsys.readouterr().err
    assert main(["view", str(tmp_path), "--port", "70000"]) == 2
    assert "--port must be between 0 and 65535" in capsys.readouterr().err


def test_serving_loopback_and_beyond(made, capsys, monkeypatch):
    served: list[tuple[str, int]] = []
    monkeypatch.setattr(dilu.view, "serve", lambda app, sock: served.append(sock.getsockname()))
    assert main(["view", str(made["memory"]), "--port", "0"]) == 0
    out, err = capsys.readouterr()
    assert "open http://127.0.0.1:" in out and "warning" not in err
    assert served[0][0] == "127.0.0.1" and served[0][1] > 0
    assert main(["view", str(made["memory"]), "--port", "0", "--host", "0.0.0.0"]) == 0
    out, err = capsys.readouterr()
    assert "warning: listening on 0.0.0.0, beyond this machine" in err
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    try:
        port = str(busy.getsockname()[1])
        assert main(["view", str(made["memory"]), "--port", port]) == 2
        assert "cannot listen on 127.0.0.1:" in capsys.readouterr().err
    finally:
        busy.close()


@pytest.mark.parametrize("host", ["127.0.0.1", "127.8.0.1", "localhost", "::1", "[::1]"])
def test_loopback_names(host):
    assert dilu.view.is_loopback(host)


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.4", "example.org", "::"])
def test_other_names(host):
    assert not dilu.view.is_loopback(host)
