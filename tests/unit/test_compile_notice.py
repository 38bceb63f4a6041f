"""The launcher tells the user once when the agents compile their NLPs (a first run waits)."""

from __future__ import annotations

from agents import codegen
from sim.runtime.launch import _CompileNotice


def test_a_build_in_any_log_is_told_once_even_when_split_between_reads(tmp_path, capsys):
    a, b = tmp_path / "f1.log", tmp_path / "leader.log"
    a.write_text("2026 agents.daemon INFO f1 up\n")
    notice = _CompileNotice([a, b, tmp_path / "not_yet.log"])
    notice.poll(0.0)
    assert not notice.told and capsys.readouterr().err == ""
    mark = codegen.COMPILING
    with b.open("a") as f:  # the mark arrives in two writes, one read between them
        f.write("2026 agents.codegen INFO " + mark[:7])
    notice.poll(1.0)
    assert not notice.told
    with b.open("a") as f:
        f.write(mark[7:] + " into /cache/nlp_x.so (once per problem)\n")
    notice.poll(1.2)  # within half a second of the last look: not read yet
    assert not notice.told
    notice.poll(2.0)
    assert notice.told
    err = capsys.readouterr().err
    assert err.count("compiling the optimal control problems") == 1
    with a.open("a") as f:
        f.write(mark + " again\n")
    notice.poll(3.0)
    assert capsys.readouterr().err == ""  # once per run
