"""Regenerates the committed Python stubs of proto/tissuescan/v1/env.proto (grpcio-tools).

Run from anywhere: `python python/generate_stubs.py [OUT_DIR]`. The tests regenerate into a
temporary directory and check the committed files match.
"""
import pathlib
import sys
import tempfile

from grpc_tools import protoc

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "python" / "tissue_scan_gym" / "_pb"


def generate(out_dir: pathlib.Path) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        args = ["protoc", f"-I{ROOT / 'proto'}", f"--python_out={tmp}", f"--grpc_python_out={tmp}", "tissuescan/v1/env.proto"]
        if protoc.main(args) != 0:
            raise SystemExit("protoc failed")
        generated = pathlib.Path(tmp) / "tissuescan" / "v1"
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "env_pb2.py").write_text((generated / "env_pb2.py").read_text())
        # The gRPC module imports its messages by absolute package path; make it relative.
        grpc_code = (generated / "env_pb2_grpc.py").read_text()
        grpc_code = grpc_code.replace("from tissuescan.v1 import env_pb2", "from . import env_pb2")
        (out_dir / "env_pb2_grpc.py").write_text(grpc_code)


if __name__ == "__main__":
    generate(pathlib.Path(sys.argv[1]) if len(sys.argv) > 1 else PACKAGE)
