"""The minimal publisher printed in `ipc-schemas/README.md` works as written: a third party who
copies it gets a frame that vigil receives and validates (the model id included)."""

import re

import vigil_ipc as ipc
from conftest import REPO


def readme_publisher():
    text = (REPO / "ipc-schemas" / "README.md").read_text()
    start = text.index("A minimal publisher of one `action` frame")
    block = re.search(r"```python\n(.*?)```", text[start:], re.S)
    assert block, "the README has no publisher example"
    return block.group(1)


def test_the_readme_publisher_sends_a_frame_vigil_accepts(env, vigil):
    code = readme_publisher()
    assert '"vigil", "robot0"' in code
    code = code.replace('"vigil", "robot0"', f'"{env.prefix}", "robot0"')
    model = f"{ipc.model_id('my-vla', 0, 'mean'):x}"
    echo = vigil("ipc", "echo", "--signal", "action", "--count", "1", "--timeout-s", "60",
                 "--model-id", model)
    echo.wait_event("ready")
    scope = {}
    exec(compile(code, "ipc-schemas/README.md", "exec"), scope)
    summary = echo.wait_event("summary")
    assert echo.wait() == 0, echo.stderr()
    assert summary["received"] == 1 and summary["rejected"] == {}, summary
    (frame,) = echo.frames()
    assert frame["valid"] is True, frame
    assert frame["payload_len"] == 28
    scope.clear()  # drop the example's ports before the environment's files go
