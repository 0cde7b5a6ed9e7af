"""The paper's Example 2 as the tests write it: a minimal linear scenario, as a file's text
and as a scenario document."""

from __future__ import annotations

#: Example 2's [cost], [bounds] and [initial] tables, the end of every Example-2 text.
EXAMPLE2_TABLES = """[cost]
Q = [[0.001, 0.0], [0.0, 0.001]]
R = [[1.0]]
[bounds]
W = [[9.0, 0.0], [0.0, 25.0]]
V = [[4e-4]]
[initial]
xhat = [2.0, 10.0]
P = [[100.0, 0.0], [0.0, 100.0]]
"""


def example2_toml(steps: int) -> str:
    """Example 2 (forward Euler, T = 0.01 s) as a scenario file of ``steps`` steps, every
    key written out (the shipped ``paper-example2`` has more)."""
    return f"""steps = {steps}
dt = 0.01
[system]
A = [[1.0, 0.01], [-11.725, 0.538]]
B = [[0.0], [11.725]]
C = [[1.0, 0.0]]
""" + EXAMPLE2_TABLES


def example2_doc(steps: int | None = None) -> dict:
    """Example 2 (forward Euler, T = 0.01 s) as a fresh scenario document: [system], [cost],
    [bounds] and [initial], led by ``steps`` and ``dt`` when ``steps`` is given."""
    doc: dict = {} if steps is None else {"steps": steps, "dt": 0.01}
    doc.update({
        "system": {"A": [[1.0, 0.01], [-11.725, 0.538]], "B": [[0.0], [11.725]], "C": [[1.0, 0.0]]},
        "cost": {"Q": [[0.001, 0.0], [0.0, 0.001]], "R": [[1.0]]},
        "bounds": {"W": [[9.0, 0.0], [0.0, 25.0]], "V": [[4e-4]]},
        "initial": {"xhat": [2.0, 10.0], "P": [[100.0, 0.0], [0.0, 100.0]]},
    })
    return doc
