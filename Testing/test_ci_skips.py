"""Under CI a skip for a missing tool is a failure (conftest.py): checked on a throw-away suite."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

SUITE = {
    "test_runtime_skip.py": "import pytest\n\ndef test_needs_a_tool():\n    pytest.skip('dcmtk not installed')\n",
    "test_import_skip.py": "import pytest\npytest.importorskip('no_such_package_anywhere')\n\n"
                           "def test_x():\n    pass\n",
    "test_fine.py": "def test_ok():\n    assert True\n",
}


@pytest.mark.parametrize("skipper", ["test_runtime_skip.py", "test_import_skip.py"])
@pytest.mark.parametrize("ci, expected", [("1", (1, 2)), ("", (0,))])
def test_skips_fail_only_under_ci(tmp_path, skipper, ci, expected):
    text = Path(__file__).with_name("conftest.py").read_text()
    # the kernels' warm-up fixture is not what this checks: not autouse in the copy
    (tmp_path / "conftest.py").write_text(text.replace('@pytest.fixture(scope="session", autouse=True)',
                                                       '@pytest.fixture(scope="session")'))
    for name in (skipper, "test_fine.py"):
        (tmp_path / name).write_text(SUITE[name])
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path)],
                         capture_output=True, text=True, env={**os.environ, "CI": ci}, timeout=120)
    assert out.returncode in expected, out.stdout + out.stderr
    if ci:
        assert "skipped under CI" in out.stdout
