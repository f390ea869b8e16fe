"""Shared, session-scoped fixtures: a couple of expert demos and their training set, made once per test run."""

import pytest

DEMO_ENV = "PhoneOnBase-v1"
CAMERA_SIZE = 48  # small renders keep replay, conversion and evaluation fast


@pytest.fixture(scope="session")
def phone_demos(tmp_path_factory):
    """(h5, json) of 2 successful PhoneOnBase-v1 demos recorded by `demos generate`."""
    from ms_imagine.demos import generate as G

    root = tmp_path_factory.mktemp("demos")
    rc = G.main(G.Args(env_id=DEMO_ENV, num_demos=2, seed=0, output_dir=str(root), camera_size=CAMERA_SIZE, quiet=True))
    assert rc == 0
    return G.output_paths(str(root), DEMO_ENV)


@pytest.fixture(scope="session")
def phone_training_set(phone_demos, tmp_path_factory):
    from ms_imagine.demos import convert as C

    out = tmp_path_factory.mktemp("train") / "phone.h5"
    C.convert([str(phone_demos[0])], str(out), camera_size=CAMERA_SIZE, quiet=True)
    return out


def interrupt_when(argv: list, phrase: str, timeout: float = 300, sig=None, on_signal=None) -> tuple[int, str]:
    """Run the command ``argv``, send it Ctrl-C (SIGINT; or the signal ``sig``) once ``phrase`` appears on its
    stderr (a progress bar), and return (its exit status, its stderr). ``on_signal(pid)`` runs right before the
    signal is sent."""
    import signal
    import subprocess
    import threading

    sig = signal.SIGINT if sig is None else sig

    proc = subprocess.Popen([str(a) for a in argv], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    err: list[str] = []
    seen = threading.Event()

    def read():
        for ch in iter(lambda: proc.stderr.read(1), ""):
            err.append(ch)
            if phrase in "".join(err[-len(phrase) - 40:]):
                seen.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert seen.wait(timeout=timeout), f"no {phrase!r} in {timeout} s: " + "".join(err)[-2000:]
        if on_signal is not None:
            on_signal(proc.pid)
        proc.send_signal(sig)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=10)
    return proc.returncode, "".join(err)
