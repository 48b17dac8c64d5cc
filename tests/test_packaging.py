"""Installation layout: the models/ folder is installed as ``workbench_models``."""

import subprocess
import sys


def _run(code, cwd):
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True)


def test_models_install_as_workbench_models_not_models(tmp_path):
    # outside the repository: a user's own models/ folder is never shadowed
    assert _run("import models", tmp_path).returncode != 0
    r = _run("import workbench_models.milliroller as m, workbench_models.helical as h; "
             "print(m.definition().name, h.definition().name)", tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["milliroller", "helical"]


def test_registered_models_resolve_through_entry_points(tmp_path):
    r = _run("import workbench as wb; print(' '.join(wb.available_models())); "
             "print(wb.load_model('milliroller').definition.params_file.parent.name)", tmp_path)
    assert r.returncode == 0, r.stderr
    names, folder = r.stdout.splitlines()
    assert {"milliroller", "helical"} <= set(names.split())
    assert folder == "milliroller"
