"""``python -m mrpe_dr.predict``: the entry point of :mod:`mrpe_dr.infer.predict` (poses for one
image without a BOP dataset), kept short for the command line."""

if __name__ == "__main__":
    import runpy

    runpy.run_module("mrpe_dr.infer.predict", run_name="__main__", alter_sys=True)
