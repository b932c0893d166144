"""The package as installed: version, shipped gencode up to date with proto/, typing, docs."""

from __future__ import annotations

import inspect
import re
import subprocess
import sys
from dataclasses import fields
from importlib import resources

import grvln
import grvln.aio
import grvln.r2r
from grvln._proto import navigator_pb2 as pb
from grvln.types import ModelInfo, ServerLimits

from conftest import REPO


def test_version_is_the_workspace_crate_version():
    cargo = (REPO / "Cargo.toml").read_text()
    section = cargo.split("[workspace.package]", 1)[1]
    version = re.search(r'^version\s*=\s*"([^"]+)"', section, re.M)
    assert version, "no version in [workspace.package]"
    assert grvln.__version__ == version.group(1)


def test_shipped_gencode_matches_proto():
    # The regeneration script, in check mode, against the real proto/ (grpcio-tools pinned).
    script = REPO / "clients" / "python" / "scripts" / "generate_proto.py"
    out = subprocess.run([sys.executable, str(script), "--check"], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_shipped_descriptor_equals_protoc_on_proto(tmp_path):
    # Independent of the gencode's text: the installed module's file descriptor is what protoc
    # makes of proto/ today.
    from google.protobuf import descriptor_pb2
    from grpc_tools import protoc

    out = tmp_path / "set.pb"
    assert protoc.main(["protoc", f"-I{REPO / 'proto'}", f"--descriptor_set_out={out}", "vln/v1/navigator.proto"]) == 0
    fresh = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes()).file[0]
    shipped = descriptor_pb2.FileDescriptorProto.FromString(pb.DESCRIPTOR.serialized_pb)

    def without_json_names(messages):  # protoc's descriptor set adds them, gencode does not
        for m in messages:
            for f in m.field:
                f.ClearField("json_name")
            without_json_names(m.nested_type)

    without_json_names(fresh.message_type)
    assert shipped == fresh


def test_model_info_has_every_proto_field():
    assert {f.name for f in pb.ModelInfo.DESCRIPTOR.fields} == {f.name for f in fields(ModelInfo)}
    assert {f.name for f in pb.ServerLimits.DESCRIPTOR.fields} == {f.name for f in fields(ServerLimits)}


def test_typed_and_documented():
    assert resources.files("grvln").joinpath("py.typed").is_file()
    for module in (grvln, grvln.aio, grvln.r2r):
        for name in module.__all__:
            obj = getattr(module, name)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                assert inspect.getdoc(obj), f"{module.__name__}.{name} has no docstring"
                for attr, member in vars(obj).items() if inspect.isclass(obj) else ():
                    if not attr.startswith("_") and inspect.isfunction(member):
                        assert inspect.getdoc(member), f"{module.__name__}.{name}.{attr} has no docstring"


def test_exceptions_share_one_base_with_codes():
    import grpc

    for cls, code in [
        (grvln.InvalidArgument, grpc.StatusCode.INVALID_ARGUMENT),
        (grvln.NotFound, grpc.StatusCode.NOT_FOUND),
        (grvln.ResourceExhausted, grpc.StatusCode.RESOURCE_EXHAUSTED),
        (grvln.Unauthenticated, grpc.StatusCode.UNAUTHENTICATED),
        (grvln.Unavailable, grpc.StatusCode.UNAVAILABLE),
        (grvln.DeadlineExceeded, grpc.StatusCode.DEADLINE_EXCEEDED),
    ]:
        assert issubclass(cls, grvln.NavigatorError)
        assert cls("x").code == code
