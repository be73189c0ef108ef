"""The installed environment: one OpenCV distribution owns `cv2`, and pip's metadata is sound.

Two OpenCV wheels (e.g. `opencv-python-headless` from one requirement and mediapipe's
`opencv-contrib-python`) unpack into the same `cv2/` folder, whichever installed last wins,
and removing either breaks the other (docs/mediapipe.md). Nothing at run time notices, so
this checks the environment the suite runs in, which on CI is the README's fresh install.
"""

import importlib.metadata as md
import re
import subprocess
import sys
from pathlib import Path

import cv2
from packaging.requirements import Requirement

#: every PyPI distribution that ships the top-level `cv2` package
OPENCV_DISTRIBUTIONS = {"opencv-python", "opencv-python-headless", "opencv-contrib-python",
                        "opencv-contrib-python-headless"}


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def installed_opencv() -> list[md.Distribution]:
    return [d for d in md.distributions()
            if canonical(d.metadata["Name"]) in OPENCV_DISTRIBUTIONS]


def dependency_closure(root: str, extras: set[str]) -> set[str]:
    """`root` with `extras` and every installed distribution it requires, transitively,
    following only the requirements whose markers hold here."""
    seen: set[tuple[str, frozenset[str]]] = set()
    todo = [(canonical(root), frozenset(extras))]
    while todo:
        name, wanted = todo.pop()
        if (name, wanted) in seen:  # a name comes back with other extras (`all` → itself)
            continue
        seen.add((name, wanted))
        try:
            requires = md.distribution(name).requires or []
        except md.PackageNotFoundError:
            continue
        for text in requires:
            req = Requirement(text)
            if req.marker is None or any(req.marker.evaluate({"extra": e})
                                         for e in wanted | {""}):
                todo.append((canonical(req.name), frozenset(req.extras)))
    return {name for name, _ in seen}


def test_one_opencv_distribution_owns_cv2():
    dists = installed_opencv()
    names = sorted(d.metadata["Name"] for d in dists)
    assert len(dists) == 1, f"cv2 comes from {names}: two wheels share one cv2/ folder"
    (dist,) = dists
    owned = {Path(dist.locate_file(f)).resolve() for f in dist.files or []}
    assert Path(cv2.__file__).resolve() in owned, (cv2.__file__, names)


def test_pip_finds_no_broken_requirement_among_the_agents_dependencies():
    res = subprocess.run([sys.executable, "-m", "pip", "check"], capture_output=True,
                         text=True, timeout=120)
    ours = dependency_closure("edge-agent", {"all", "test"})
    # "pkg 1.0 has requirement x<2, but you have x 2.1." / "pkg 1.0 requires x, which is not
    # installed.": the line's first word is the distribution whose requirement is broken
    broken = [line for line in res.stdout.splitlines()
              if line.split() and canonical(line.split()[0]) in ours]
    assert not broken, "\n".join(broken)
