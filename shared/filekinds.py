"""Which of the stack's three kinds of config file a file looks like, for the error of a command
given the wrong one.

``--config`` is a service's settings YAML for the services and ``cabbage calib``, a Zenoh JSON5
config for the router and the farm, and a simulator YAML for ``cabbage fusion sim-calib`` (and
``sim://...?config=``). Each reader's own error ("not valid YAML", "unknown field `robot`") says
what is wrong with the file, not that it is another kind; :func:`wrong_kind` adds that.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

Kind = Literal["settings", "zenoh", "sim"]

# Top-level sections of a Zenoh config (eclipse-zenoh 1.x): mappings there, never a setting's value.
_ZENOH_SECTIONS = {"connect", "listen", "scouting", "transport", "access_control", "adminspace", "routing",
                   "plugins", "plugins_loading", "timestamping", "metadata", "qos", "open", "aggregation",
                   "downsampling", "low_pass_filter"}
_ZENOH_MODES = {"router", "peer", "client"}  # `mode` is also a setting (sync's window / nearest)
_SIM_SECTIONS = {"field", "rig", "sun", "camera", "robot"}  # services.sim.config.SimConfig: mappings there


NAME = {"settings": "a service's settings YAML", "zenoh": "a Zenoh JSON5 config", "sim": "a simulator config YAML"}
WHERE = {
    "settings": "a service's settings YAML (robot, zenoh_connect, ...: the settings its --help lists), which "
                "the services and `cabbage calib` read by --config or CABBAGE_CONFIG",
    "zenoh": "a Zenoh JSON5 config, which the router and `cabbage farm` read by --config and a service by "
             "CABBAGE_ZENOH_CONFIG",
    "sim": "a simulator config YAML (seed, field, rig, robot, ...), which `cabbage fusion sim-calib --config` "
           "and a sim:// URL's ?config= read",
}


def guess(path: str | Path) -> Kind | None:
    """The kind ``path`` looks like, or None where it cannot be read or looks like none of them."""
    import yaml

    p = Path(path)
    try:
        text = p.read_text(errors="replace")
    except OSError:
        return None
    head = text.lstrip()
    if p.suffix in (".json5", ".json") or head.startswith(("//", "/*")):
        return "zenoh"  # JSON5 comments are no YAML
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError:
        return "zenoh" if head.startswith("{") else None
    if not isinstance(doc, dict):
        return None
    from shared.settings import ServiceSettings  # shared.settings imports this module

    top = {str(k) for k in doc}
    mappings = {str(k) for k, v in doc.items() if isinstance(v, dict)}
    if top & (set(ServiceSettings.model_fields) - {"robot"}) or isinstance(doc.get("robot"), str):
        return "settings"
    if mappings & _SIM_SECTIONS:
        return "sim"
    if mappings & _ZENOH_SECTIONS or doc.get("mode") in _ZENOH_MODES:
        return "zenoh"
    return None


def wrong_kind(path: str | Path, want: Kind) -> str:
    """A sentence to add to an error about ``path``, read as ``want``, where it looks like another
    kind of file; empty otherwise."""
    got = guess(path)
    if got is None or got == want:
        return ""
    return f" ({path} looks like {WHERE[got]}; this command wants {NAME[want]})"
