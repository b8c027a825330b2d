"""`dtxd service install | uninstall`: the systemd unit, the udev rules and the config, for this venv.

The unit runs the `dtxd` of the environment the installer runs from, so a venv anywhere (a
clone's `.venv`, `pipx`, `/opt/dtxd/venv`) gets a unit that starts it. The config file is
written only when it is missing: it is the user's to edit. Every path is below `root` (`/`
on the robot; a folder in the tests).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from dtxd import assets

UNIT = "etc/systemd/system/dtxd.service"
RULES = "etc/udev/rules.d/99-dtxd.rules"
CONFIG = "etc/dtxd/dtxd.toml"
ANY_SERIAL = ""  # no --adapter-serial: the rule matches every U2D2 (FTDI 0403:6014)


class InstallError(ValueError):
    """A file that cannot be written or removed; the message names it."""


@dataclass(frozen=True)
class Service:
    """What the installer writes: for whom, with which config, and the servo adapter's serial."""

    user: str = "dtxd"
    config: str = "/" + CONFIG
    adapter_serial: str = ANY_SERIAL
    executable: str = ""  # the dtxd to run; empty: this environment's own

    def dtxd(self) -> str:
        if self.executable:
            return self.executable
        script = Path(sys.executable).parent / "dtxd"
        return str(script) if script.exists() else f"{sys.executable} -m dtxd.cli"


def unit(service: Service) -> str:
    """The dtxd.service text for `service` (the shipped template with its ExecStart, user and config)."""
    text = assets.path("systemd/dtxd.service.in").read_text()
    for name, value in (("dtxd", service.dtxd()), ("user", service.user), ("config", service.config)):
        text = text.replace(f"@{name}@", value)
    return text


def rules(service: Service) -> str:
    """The udev rules, matching the servo adapter by its serial when one is given."""
    text = assets.path("systemd/99-dtxd.rules").read_text()
    serial = f', ATTRS{{serial}}=="{service.adapter_serial}"' if service.adapter_serial else ""
    return text.replace(', ATTRS{serial}=="ADAPTER_SERIAL"', serial)


def files(service: Service) -> dict[str, str]:
    """Each file by its path below the root, and its text."""
    return {
        UNIT: unit(service),
        RULES: rules(service),
        service.config.lstrip("/"): assets.path("systemd/dtxd.toml").read_text(),
    }


def install(service: Service, root: Path = Path("/")) -> list[str]:
    """Write the unit and the rules (replacing them) and the config (if missing); the lines to tell the user."""
    said = []
    for rel, text in files(service).items():
        target = root / rel
        if rel == service.config.lstrip("/") and target.exists():
            said.append(f"kept {target} (it exists)")
            continue
        _write(target, text)
        said.append(f"wrote {target}")
    said.append("next: systemctl daemon-reload && udevadm control --reload-rules && udevadm trigger")
    said.append(f"      useradd --system --groups dialout,audio,video,plugdev {service.user}  (if missing)")
    said.append("      systemctl enable --now dtxd; journalctl -u dtxd -f")
    return said


def uninstall(service: Service, root: Path = Path("/")) -> list[str]:
    """Remove the unit and the rules, and the config if it is still the shipped one."""
    said = []
    shipped = assets.path("systemd/dtxd.toml").read_text()
    for rel in (UNIT, RULES, service.config.lstrip("/")):
        target = root / rel
        if not target.exists():
            continue
        if rel == service.config.lstrip("/") and target.read_text() != shipped:
            said.append(f"kept {target} (edited)")
            continue
        _remove(target)
        said.append(f"removed {target}")
    said.append("next: systemctl daemon-reload && udevadm control --reload-rules")
    return said


def _write(target: Path, text: str) -> None:
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".new")
        tmp.write_text(text)
        tmp.replace(target)  # a unit is never seen half written
    except OSError as exc:
        raise InstallError(f"cannot write {target}: {exc.strerror or exc}") from None


def _remove(target: Path) -> None:
    try:
        target.unlink()
    except OSError as exc:
        raise InstallError(f"cannot remove {target}: {exc.strerror or exc}") from None
