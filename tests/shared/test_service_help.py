"""Each service's --help opens with a plain sentence (the reST-quoted command of its ``__main__``
docstring is the usage line's already) and lists its settings."""

import importlib

import pytest

from shared.service import run_main


@pytest.mark.parametrize("name, cls_path", [
    ("camera", "services.camera.service:CameraSettings"),
    ("sync", "services.sync.service:SyncSettings"),
    ("fusion", "services.fusion.service:FusionSettings"),
    ("sim", "services.sim.service:SimSettings"),
])
def test_help_opens_with_a_plain_sentence(capsys, name, cls_path):
    mod, cls = cls_path.split(":")
    settings_cls = getattr(importlib.import_module(mod), cls)
    doc = importlib.import_module(f"services.{name}.__main__").__doc__
    assert doc.startswith(f"``python -m services.{name}``: ")
    with pytest.raises(SystemExit):
        run_main(name, settings_cls, lambda svc: None, argv=["--help"], description=doc)
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith(f"usage: python -m services.{name} ")
    description = out[2]
    assert "``" not in description and description[0].isupper(), description
    assert any(line.startswith("  CABBAGE_ROBOT ") for line in out)
