"""``python -m mrpe_dr.eval_features``: the old entry point of ``python -m mrpe_dr.eval.features``
(:mod:`mrpe_dr.eval.features`), kept so that the commands written down in docs/results.md still run."""

if __name__ == "__main__":
    import runpy

    runpy.run_module("mrpe_dr.eval.features", run_name="__main__", alter_sys=True)
