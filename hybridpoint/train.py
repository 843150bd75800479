"""``python -m hybridpoint.train ...`` (and ``torchrun ... -m hybridpoint.train ...``): the older
spelling of ``-m hybridpoint.cli.train train ...``. The library is ``hybridpoint.training``;
this module only runs the CLI module by name (it imports nothing of the CLI)."""

if __name__ == "__main__":
    import runpy
    import sys

    sys.argv[1:1] = ["train"]
    runpy.run_module("hybridpoint.cli.train", run_name="__main__", alter_sys=True)
