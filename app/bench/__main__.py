"""`python -m app.bench ...`: the same commands as `sevln bench ...`."""

from app.bench.cli import bench_app

if __name__ == "__main__":
    bench_app(prog_name="sevln bench")
