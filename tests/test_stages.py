"""StageRunner in a multi-process run: the writer runs and records; the others wait, then read."""

from jaxpose.stages import StageRunner


def test_other_processes_run_only_shared_stages_and_read_the_writers_record(tmp_path):
    ran, synced = [], []
    writer = StageRunner(tmp_path, ["a", "b"], echo=lambda _: None, writer=True, sync=synced.append)
    other = StageRunner(tmp_path, ["a", "b"], echo=lambda _: None, writer=False, sync=synced.append)

    # The writer's stages complete before the other process passes the barrier (as a barrier ensures).
    assert writer.run("a", lambda: ran.append("writer a") or {"x": 1}) == {"x": 1}
    assert other.run("a", lambda: ran.append("other a") or {"x": 2}) == {"x": 1}
    assert writer.run("b", lambda: ran.append("writer b") or {"y": 3}, everywhere=True) == {"y": 3}
    assert other.run("b", lambda: ran.append("other b") or {"y": 4}, everywhere=True) == {"y": 3}
    assert ran == ["writer a", "writer b", "other b"]
    assert synced == ["a", "a", "b", "b"]
    assert set(StageRunner(tmp_path, ["a", "b"], echo=lambda _: None).record) == {"a", "b"}
