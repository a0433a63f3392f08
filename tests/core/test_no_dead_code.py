"""What issue 27 took out of the add-on stays out: code the product never ran (or only the
tests did) and a wheel requirement nothing imports."""

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
REMOVED = {"Cancelled", "merge_by_masks", "exact_binary_cut", "otsu", "threshold_values"}


def _addon_sources():
    return sorted((ROOT / "addon").rglob("*.py"))


def test_removed_helpers_are_not_defined_in_the_addon():
    defined = set()
    for path in _addon_sources():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
                defined.add(node.name)
    assert defined & REMOVED == set()


def test_every_bundled_requirement_is_imported_by_the_addon():
    sys.path.insert(0, str(ROOT / "headless"))
    import build_extension as B

    imported = set()
    for path in _addon_sources():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                imported.add(node.module.split(".")[0])
    module_of = {
        "scipy": "scipy",
        "trimesh": "trimesh",
        "opencv-python-headless": "cv2",
        "onnxruntime": "onnxruntime",
        "pycut-pursuit": "pycut_pursuit",
        "scikit-image": "skimage",
        "embreex": "embreex",
    }
    assert set(B.REQUIRED) == set(module_of)
    assert {module_of[n] for n in B.REQUIRED} <= imported
    assert "networkx" not in imported  # bundled only as scikit-image's dependency
    assert "networkx" in B.dependency_closure(python="3.11")
