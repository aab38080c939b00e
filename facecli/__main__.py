"""The facecli program: `facecli ...` (the console script) and `python -m facecli ...`."""


def run():
    from facecli._process import become_facecli

    become_facecli()  # first: a Ctrl-C while the commands import gives no traceback
    import sys

    from facecli.blas import one_thread_command, one_thread_process
    from facecli.cli import ONE_THREAD_COMMANDS  # click's group, without numpy

    one_thread_process(sys.argv[1:], ONE_THREAD_COMMANDS)  # before numpy and scipy load OpenBLAS
    from facecli import _imports

    _imports.quiet_numpy_shim()  # before anything imports scipy
    _imports.LIGHT_MESHLAB[0] = True  # this process uses pymeshlab for clean's one filter only
    from facecli.cli import main

    if not one_thread_command(sys.argv[1:], ONE_THREAD_COMMANDS):
        main()
        return
    # a per-scan stage: its outputs are written and closed when main() ends; the process then
    # ends without the interpreter's tear-down (facecli._process.exit_now)
    from facecli._process import exit_now

    try:
        main()
    except SystemExit as e:
        exit_now(e.code)
    exit_now(0)


if __name__ == "__main__":
    run()
