"""The API reference in docs/api/ matches the docstrings, and every public name has an entry."""

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "docs"))
import make_api_reference  # noqa: E402


def test_generated_reference_is_up_to_date():
    result = subprocess.run([sys.executable, str(ROOT / "docs" / "make_api_reference.py"), "--check"],
                            capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.parametrize("package", make_api_reference.PACKAGES)
def test_every_public_name_has_an_entry(package):
    module = importlib.import_module(package)
    page = (ROOT / "docs" / "api" / f"{package}.md").read_text()
    missing = [name for name in module.__all__ if f"### `{name}`" not in page]
    assert missing == []
