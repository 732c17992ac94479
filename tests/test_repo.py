"""The README's promises about the repository itself."""

import pathlib
import re
import sys

from conftest import require

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _readme_commands():
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```bash\n(.*?)\n```", text, re.S)


def test_readme_top_has_the_two_setup_commands():
    main_job, tests = _readme_commands()[:2]
    assert "pip install" in main_job and "ibvs-jax reproduce" in main_job
    assert "pip install" in tests and "pytest" in tests


def test_ci_runs_the_readme_test_command():
    test_cmd = _readme_commands()[1].strip()
    ci = (ROOT / ".ci" / "run").read_text()
    assert test_cmd in ci.splitlines(), "'.ci/run' must run the README's test command verbatim"


def test_readme_images_exist():
    text = (ROOT / "README.md").read_text()
    for path in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text):
        assert (ROOT / path).is_file(), path


def test_every_dependency_has_a_lower_bound():
    tomllib = require("tomllib" if sys.version_info >= (3, 11) else "tomli")  # tomli: the test extra on 3.10
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    deps = list(project["dependencies"])
    for extra in project["optional-dependencies"].values():
        deps += extra
    assert len(deps) >= 5
    for dep in deps:
        assert ">=" in dep, f"{dep!r} has no lower bound"
