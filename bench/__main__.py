"""`python -m bench ...`: the same commands as `sevln bench ...`."""

from bench.cli import bench_app

if __name__ == "__main__":
    bench_app(prog_name="sevln bench")
