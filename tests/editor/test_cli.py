"""``scanrig edit`` on the command line: bad input is one error line naming the file, exit status 2."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import urllib.request

import typer
from typer.testing import CliRunner

from _ci import default_sigint
from scanrig.cli.edit import edit_command

app = typer.Typer()
app.command("edit")(edit_command)
app.command("unused", hidden=True)(lambda: None)  # two commands: typer keeps "edit" as a sub-command


def test_a_missing_scans_folder_is_one_error(tmp_path):
    res = CliRunner().invoke(app, ["edit", str(tmp_path / "nowhere"), "--no-browser"])
    assert res.exit_code == 2
    assert "error:" in res.output and "nowhere" in res.output


def test_the_command_serves_and_names_a_bad_edits_file(scans, tmp_path):
    bad = scans / "jawOpen.edits.json"
    bad.write_text(json.dumps({"occlusion": {"source": [[[0.1, 0.1], [0.2, 0.2]]]}}))
    code = ("import sys, typer; from scanrig.cli.edit import edit_command; app = typer.Typer(); "
            "app.command('edit')(edit_command); app.command('x')(lambda: None); app()")
    proc = subprocess.Popen([sys.executable, "-c", code, "edit", str(scans), "--no-browser", "--resolution", "256"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=default_sigint)
    try:
        lines = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if line.startswith("scanrig editor: "):
                break
        text = "".join(lines)
        assert f"error: {bad}: occlusion.source[0]" in text, text
        url = text.split("scanrig editor: ")[1].split()[0]
        with urllib.request.urlopen(url + "api/session.json", timeout=30) as r:
            info = json.loads(r.read())
        assert "occlusion.source[0]" in info["errors"]["jawOpen"]
        proc.send_signal(signal.SIGINT)  # Ctrl-C: the server stops, the session's temporary folder goes
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        bad.unlink(missing_ok=True)
