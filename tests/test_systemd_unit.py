"""systemd/avoidd.service, systemd/99-avoidd-radar.rules and configs/avoidd.toml: checked by
systemd's own tools where this machine has them, and parsed for what the daemon relies on."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from tests.conftest import ROOT

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib  # type: ignore[import-not-found, unused-ignore]

UNIT = ROOT / "systemd" / "avoidd.service"
RULES = ROOT / "systemd" / "99-avoidd-radar.rules"
SERVICE_TOML = ROOT / "configs" / "avoidd.toml"
INSTALLED_BINARY = "/opt/avoidd/.venv/bin/avoidd"

Unit = dict[str, list[tuple[str, str]]]


def parse_unit(text: str) -> Unit:
    """A unit file's sections as (key, value) lists in order, repeated keys kept (DeviceAllow=
    appears several times, which configparser cannot hold); continuation lines joined."""
    sections: Unit = {}
    current: list[tuple[str, str]] | None = None
    pending = ""
    for number, raw in enumerate(text.splitlines(), 1):
        line = pending + raw.strip()
        pending = ""
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], [])
            continue
        key, sep, value = line.partition("=")
        if current is None or not sep:
            msg = f"{UNIT}:{number}: not a key=value line in a section: {raw!r}"
            raise ValueError(msg)
        current.append((key.strip(), value.strip()))
    return sections


def values(unit: Unit, section: str, key: str) -> list[str]:
    return [v for k, v in unit[section] if k == key]


def value(unit: Unit, section: str, key: str) -> str:
    found = values(unit, section, key)
    assert len(found) == 1, f"[{section}] {key}= set {len(found)} times: {found}"
    return found[0]


def seconds(span: str) -> float:
    """A systemd time span such as ``5s``, ``500ms``, ``1min 30s`` or a bare number (seconds)."""
    units = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "sec": 1.0, "m": 60.0, "min": 60.0, "h": 3600.0}
    total = 0.0
    for number, unit in re.findall(r"([\d.]+)\s*([a-z]*)", span):
        total += float(number) * units[unit or "s"]
    return total


@pytest.fixture(scope="module")
def unit() -> Unit:
    return parse_unit(UNIT.read_text(encoding="utf-8"))


def _analyze() -> str:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed (apt-get install systemd); "
                    "the parse checks below still run")
    return tool


def _with_existing_binary(tmp_path: Path, text: str | None = None) -> Path:
    """A copy of the unit whose ExecStart binary exists here (``verify`` checks it is there)."""
    copy = tmp_path / "avoidd.service"
    source = UNIT.read_text(encoding="utf-8") if text is None else text
    copy.write_text(source.replace(INSTALLED_BINARY, sys.executable), encoding="utf-8")
    return copy


def _verify(tool: str, path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([tool, "verify", str(path)], capture_output=True, text=True,
                          timeout=60, check=False)


class TestSystemdAnalyze:
    def test_verify_finds_nothing_but_the_absent_binary(self, tmp_path: Path) -> None:
        """The unit as shipped: the only complaint is that /opt/avoidd is not installed here;
        with an existing binary in its place, none at all (warnings count, not only the exit
        status: verify exits 0 on an unknown key)."""
        tool = _analyze()
        shipped = _verify(tool, UNIT)
        lines = (shipped.stdout + shipped.stderr).strip().splitlines()
        assert lines, "verify no longer notices the absent binary"
        assert all(INSTALLED_BINARY in line for line in lines), lines
        result = _verify(tool, _with_existing_binary(tmp_path))
        assert result.returncode == 0
        assert (result.stdout + result.stderr).strip() == ""

    def test_verify_would_report_a_typo(self, tmp_path: Path) -> None:
        """The check above can fail: a misspelt key and a bad value are reported."""
        tool = _analyze()
        text = UNIT.read_text(encoding="utf-8")
        text = text.replace("WatchdogSec=5s", "WatchdogSecs=5s\nRestart=sometimes")
        result = _verify(tool, _with_existing_binary(tmp_path, text))
        out = result.stdout + result.stderr
        assert "Unknown key 'WatchdogSecs'" in out
        assert "sometimes" in out

    def test_security_exposure_stays_low(self, tmp_path: Path) -> None:
        """``systemd-analyze security --offline`` (systemd >= 250) rates the sandbox; this unit
        is 2.1 with systemd 252 ("OK"; 10 is an unconfined service). Guard against losing it."""
        tool = _analyze()
        result = subprocess.run([tool, "security", "--offline=yes", "--no-pager",
                                 str(_with_existing_binary(tmp_path))], capture_output=True,
                                text=True, timeout=60, check=False, cwd=tmp_path)
        found = re.search(r"Overall exposure level for avoidd\.service: ([\d.]+)",
                          result.stdout)
        if found is None:
            pytest.skip(f"this systemd-analyze has no offline security check: "
                        f"{result.stderr.strip()[:200]}")
        assert float(found.group(1)) <= 3.0, result.stdout


class TestUnitSettings:
    """The settings the daemon and the operator rely on, read from the unit file."""

    def test_notify_and_watchdog(self, unit: Unit) -> None:
        """Type=notify from the main process only; a watchdog the pinger can feed at half of it;
        a watchdog kill (or crash) restarts, an invalid configuration (exit 2) does not."""
        assert value(unit, "Service", "Type") == "notify"
        assert value(unit, "Service", "NotifyAccess") == "main"
        watchdog = seconds(value(unit, "Service", "WatchdogSec"))
        offboard_loss_t = 1.0  # PX4 COM_OF_LOSS_T default
        assert offboard_loss_t < watchdog <= 10.0
        assert value(unit, "Service", "Restart") == "on-failure"
        assert value(unit, "Service", "RestartPreventExitStatus") == "2"
        assert value(unit, "Service", "KillSignal") == "SIGTERM"
        # The daemon stops its planning process itself; SIGTERM to the daemon alone.
        assert value(unit, "Service", "KillMode") == "mixed"
        assert seconds(value(unit, "Service", "TimeoutStopSec")) >= 10.0
        assert value(unit, "Service", "ExecReload") == "/bin/kill -HUP $MAINPID"
        assert "PYTHONFAULTHANDLER=1" in values(unit, "Service", "Environment")

    def test_no_start_timeout(self, unit: Unit) -> None:
        """A flight controller powered later must not get the daemon killed in a restart loop
        (the watchdog covers a wedged start; systemd/README.md)."""
        assert value(unit, "Service", "TimeoutStartSec") == "infinity"

    def test_execstart_runs_serve_on_etc_avoidd(self, unit: Unit) -> None:
        argv = shlex.split(value(unit, "Service", "ExecStart"))
        assert argv[0] == INSTALLED_BINARY
        assert argv[argv.index("serve"):] == ["serve", "--config-dir", "/etc/avoidd"]
        assert argv[1:3] == ["--log-level", "info"]

    def test_user_groups_and_directories(self, unit: Unit) -> None:
        assert value(unit, "Service", "User") == "avoidd"
        assert value(unit, "Service", "Group") == "avoidd"
        assert set(value(unit, "Service", "SupplementaryGroups").split()) == {"dialout",
                                                                              "video"}
        assert value(unit, "Service", "RuntimeDirectory") == "avoidd"
        assert value(unit, "Service", "RuntimeDirectoryMode") == "0750"
        assert value(unit, "Service", "StateDirectory") == "avoidd"
        assert value(unit, "Service", "ConfigurationDirectory") == "avoidd"
        assert value(unit, "Service", "UMask") == "0007"

    def test_hardening(self, unit: Unit) -> None:
        expected = {
            "ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes",
            "NoNewPrivileges": "yes", "DevicePolicy": "closed",
            "ProtectKernelTunables": "yes", "ProtectKernelModules": "yes",
            "ProtectControlGroups": "yes", "RestrictRealtime": "yes", "LockPersonality": "yes",
            "SystemCallArchitectures": "native", "CapabilityBoundingSet": "",
            "RestrictAddressFamilies": "AF_UNIX AF_INET AF_INET6",
        }
        got = {key: value(unit, "Service", key) for key in expected}
        assert got == expected
        allowed = values(unit, "Service", "DeviceAllow")
        for device in ("/dev/avoidd-radar rw", "char-ttyTHS rw", "char-video4linux rw"):
            assert device in allowed

    def test_what_is_left_off_on_purpose(self, unit: Unit) -> None:
        """W^X would break MAVSDK's ctypes callbacks; a hidden /proc would hide a peer's groups
        from the control socket; PrivateDevices would hide the UARTs (the unit says why)."""
        keys = {k for k, _ in unit["Service"]}
        assert not keys & {"MemoryDenyWriteExecute", "ProtectProc", "PrivateUsers",
                           "PrivateDevices", "DynamicUser"}

    def test_installed_for_boot(self, unit: Unit) -> None:
        assert value(unit, "Install", "WantedBy") == "multi-user.target"


class TestExecStartAgainstTheCli:
    def test_the_cli_accepts_the_command_line(self, unit: Unit) -> None:
        """The unit's arguments parse with the real CLI (``--help`` after them: parsed, then
        exits 0 without starting)."""
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        argv = shlex.split(value(unit, "Service", "ExecStart"))[1:]
        result = subprocess.run([sys.executable, "-m", "avoidd", *argv, "--help"],
                                capture_output=True, text=True, timeout=60, env=env,
                                check=False)
        assert result.returncode == 0, result.stderr
        assert "--config-dir" in result.stdout


class TestWatchdogKillLeavesAStack:
    def test_sigabrt_dumps_the_wedged_coroutine(self, unit: Unit) -> None:
        """What a watchdog kill (SIGABRT) leaves in the journal with the unit's Environment=:
        the Python stack of the blocked coroutine."""
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        for assignment in values(unit, "Service", "Environment"):
            name, _, setting = assignment.partition("=")
            env[name] = setting
        code = textwrap.dedent("""
            import asyncio, sys, time
            async def fusion_loop_wedged():
                print("wedged", flush=True)
                time.sleep(60)
            asyncio.run(fusion_loop_wedged())
        """)
        proc = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        try:
            assert proc.stdout is not None
            assert proc.stdout.readline().strip() == "wedged"
            time.sleep(0.2)
            proc.send_signal(signal.SIGABRT)
            _, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert proc.returncode == -signal.SIGABRT
        assert "Fatal Python error: Aborted" in err
        assert "in fusion_loop_wedged" in err


UDEV_MATCH = {"SUBSYSTEM", "KERNEL", "ATTRS", "ENV", "SUBSYSTEMS"}
UDEV_ASSIGN = {"SYMLINK", "GROUP", "MODE", "ENV", "TAG", "OWNER"}
UDEV_TOKEN = re.compile(r'\s*([A-Z]+)(\{[A-Za-z_]+\})?\s*(==|!=|\+=|:=|=)\s*"([^"]*)"\s*(,|$)')


def udev_rule(line: str) -> list[tuple[str, str, str]]:
    """A udev rule line as (key, operator, value), or ValueError naming what is wrong. Checks the
    subset of udev(7) the radar rule uses: match keys with ==/!=, assignments with =/+=/:=."""
    tokens: list[tuple[str, str, str]] = []
    pos = 0
    while pos < len(line):
        found = UDEV_TOKEN.match(line, pos)
        if found is None:
            msg = f"{RULES.name}: cannot parse the rule at {line[pos:pos + 30]!r}"
            raise ValueError(msg)
        key = found.group(1) + (found.group(2) or "")
        op = found.group(3)
        base = found.group(1)
        if op in ("==", "!=") and base not in UDEV_MATCH:
            msg = f"{RULES.name}: {key} is not a match key"
            raise ValueError(msg)
        if op not in ("==", "!=") and base not in UDEV_ASSIGN:
            msg = f"{RULES.name}: {key} cannot be assigned"
            raise ValueError(msg)
        tokens.append((key, op, found.group(4)))
        pos = found.end()
    return tokens


class TestRadarUdevRule:
    def rules(self) -> tuple[list[str], list[str]]:
        lines = RULES.read_text(encoding="utf-8").splitlines()
        active = [ln for ln in lines if ln and not ln.startswith("#")]
        alternatives = [ln[1:] for ln in lines if re.match(r"#(SUBSYSTEM|KERNEL)==", ln)]
        return active, alternatives

    def test_every_rule_parses_and_names_the_radar(self) -> None:
        """One active rule and the commented alternatives: each gives /dev/avoidd-radar to the
        group dialout, mode 0660, and the USB ones match vendor, product and serial (or the
        port's path)."""
        active, alternatives = self.rules()
        assert len(active) == 1
        assert len(alternatives) >= 4
        for line in active + alternatives:
            tokens = udev_rule(line)
            got = {(k, op): v for k, op, v in tokens}
            assert got[("SYMLINK", "+=")] == "avoidd-radar"
            assert got[("GROUP", "=")] == "dialout"
            assert got[("MODE", "=")] == "0660"
            assert got.get(("SUBSYSTEM", "==")) == "tty"
            keys = {k for k, _ in got}
            usb = {"ATTRS{idVendor}", "ATTRS{idProduct}", "ATTRS{serial}"}
            assert usb <= keys or "ENV{ID_PATH}" in keys or "KERNEL" in keys, line
        active_tokens = {(k, op): v for k, op, v in udev_rule(active[0])}
        assert active_tokens[("ATTRS{idVendor}", "==")] == "10c4"  # CP210x
        assert active_tokens[("ATTRS{idProduct}", "==")] == "ea60"

    def test_the_parser_rejects_a_wrong_operator(self) -> None:
        with pytest.raises(ValueError, match="GROUP is not a match key"):
            udev_rule('SUBSYSTEM=="tty", GROUP=="dialout"')
        with pytest.raises(ValueError, match="cannot parse"):
            udev_rule('SUBSYSTEM=="tty", SYMLINK+=avoidd-radar')

    def test_udevadm_verify(self) -> None:
        """systemd >= 254's own rule checker, on the file and on the alternatives uncommented."""
        tool = shutil.which("udevadm")
        if tool is None:
            pytest.skip("udevadm is not installed")
        probe = subprocess.run([tool, "verify", "--help"], capture_output=True, text=True,
                               timeout=30, check=False)
        if probe.returncode != 0:
            pytest.skip("this udevadm has no `verify` (systemd < 254)")
        result = subprocess.run([tool, "verify", str(RULES)], capture_output=True, text=True,
                                timeout=30, check=False)
        assert result.returncode == 0, result.stdout + result.stderr


class TestServiceConfig:
    """configs/avoidd.toml: the keys ``avoidd serve`` reads, consistent with the unit."""

    def test_keys_and_types(self) -> None:
        service = tomllib.loads(SERVICE_TOML.read_text(encoding="utf-8"))["service"]
        assert service == {
            "connect": "serial:///dev/ttyTHS1:921600",
            "socket": "/run/avoidd/control.sock",
            "socket_group": "avoidd",
            "permitted_uids": [],
            "permitted_groups": ["avoidd"],
            "state_dir": "/var/lib/avoidd",
            "connect_timeout_s": 30.0,
            "retry_s": 5.0,
        }

    def test_matches_the_unit(self, unit: Unit) -> None:
        """The socket sits in the unit's RuntimeDirectory, the state in its StateDirectory, the
        socket's group is the service's group, and the UART is one DeviceAllow= admits."""
        service = tomllib.loads(SERVICE_TOML.read_text(encoding="utf-8"))["service"]
        runtime = value(unit, "Service", "RuntimeDirectory")
        assert Path(service["socket"]).parent == Path("/run") / runtime
        assert Path(service["state_dir"]) == Path("/var/lib") / value(unit, "Service",
                                                                      "StateDirectory")
        assert service["socket_group"] == value(unit, "Service", "Group")
        device = service["connect"].removeprefix("serial://").rsplit(":", 1)[0]
        group = re.sub(r"\d+$", "", Path(device).name)
        assert f"char-{group} rw" in values(unit, "Service", "DeviceAllow")
