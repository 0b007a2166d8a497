"""The README's research-script example runs as written."""

import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_readme_python_example_runs(capsys):
    with open(os.path.join(ROOT, "README.md")) as f:
        blocks = re.findall(r"```python\n(.*?)```", f.read(), flags=re.S)
    assert blocks, "README has no python example"
    namespace = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    final, saved = namespace["final"], namespace["saved"]
    assert final.position.shape == (1, 3) and saved.position.shape == (10, 1, 3)
    out = capsys.readouterr().out
    assert out.strip()  # it printed the positions and the gradient
    g = namespace["g"]
    assert float(g.contact.friction) < 0 and float(g.contact.wall_friction) < 0  # friction is at work
    assert namespace["ends"].position.shape == (4, 8, 3)
