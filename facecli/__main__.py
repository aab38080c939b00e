"""The facecli program: `facecli ...` (the console script) and `python -m facecli ...`."""


def run():
    from facecli._process import become_facecli

    become_facecli()  # first: a Ctrl-C while the commands import gives no traceback
    import sys

    from facecli.blas import one_thread_process

    one_thread_process(sys.argv[1:])  # before numpy and scipy load OpenBLAS
    from facecli._imports import quiet_numpy_shim

    quiet_numpy_shim()  # before anything imports scipy
    from facecli.cli import main

    main()


if __name__ == "__main__":
    run()
