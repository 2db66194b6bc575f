"""Certificate dates, as openssl reads them (the doctor's check and the router's start share it)."""

from __future__ import annotations

import shutil
import subprocess
from datetime import UTC, datetime
from pathlib import Path


def days_left(pem: str | Path) -> float | str | None:
    """Days until the certificate in ``pem`` expires (negative: expired); a string saying why it
    cannot be read; None where there is no openssl to ask."""
    if shutil.which("openssl") is None:
        return None
    r = subprocess.run(["openssl", "x509", "-in", str(pem), "-noout", "-enddate"], capture_output=True, text=True,
                       check=False)
    if r.returncode != 0 or not r.stdout.startswith("notAfter="):
        return "not a certificate openssl can read"
    end = datetime.strptime(r.stdout.strip().split("=", 1)[1], "%b %d %H:%M:%S %Y %Z").replace(tzinfo=UTC)
    return (end - datetime.now(UTC)).total_seconds() / 86400
