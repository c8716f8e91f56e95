"""The progress bar: in place on a terminal, one line per update in a log; transient bars vanish."""

import io

from shadowfit.progress import ProgressBar


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_a_bar_in_a_log_writes_one_line_per_update():
    log = io.StringIO()
    bar = ProgressBar("synth", log)
    for done in (1, 2, 3):
        bar(done, 3, f"frame {done}")
    lines = log.getvalue().splitlines()
    assert len(lines) == 3 and lines[-1].startswith("synth [" + "#" * 24 + "] 3/3") and lines[-1].endswith("frame 3")


def test_a_bar_on_a_terminal_redraws_in_place_and_ends_with_a_newline():
    terminal = Terminal()
    bar = ProgressBar("synth", terminal)
    bar(1, 2)
    bar(2, 2)
    text = terminal.getvalue()
    assert text.count("\r") == 2 and text.endswith("\x1b[K\n") and "1/2" in text and "2/2" in text


def test_a_transient_bar_is_erased_on_a_terminal_and_silent_in_a_log():
    terminal, log = Terminal(), io.StringIO()
    for stream in (terminal, log):
        bar = ProgressBar("fit: poses", stream, transient=True)
        for done in range(1, 13):
            bar(done, 12)
    assert log.getvalue() == ""
    assert "11/12" in terminal.getvalue() and terminal.getvalue().endswith("\r\x1b[K") and "\n" not in terminal.getvalue()
