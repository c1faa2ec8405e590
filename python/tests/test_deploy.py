"""The deployment manifests are valid Kubernetes objects (checked offline against the API
schemas) and agree with each other and with the binaries they run."""
import pathlib
import re
import subprocess

import kubernetes_validate
import pytest
import yaml

from conftest import workspace_bin

DEPLOY = pathlib.Path(__file__).resolve().parents[2] / "deploy"
K8S_VERSION = "1.31.0"


def documents():
    return [(path.name, doc) for path in sorted((DEPLOY / "k8s").glob("*.yaml")) for doc in yaml.safe_load_all(path.read_text()) if doc]


def by_kind(kind):
    return [doc for _, doc in documents() if doc["kind"] == kind]


def job(name):
    return next(doc for doc in by_kind("Job") if doc["metadata"]["name"] == name)


def job_args(name):
    return job(name)["spec"]["template"]["spec"]["containers"][0]["args"]


def flag_value(args, flag):
    return args[args.index(flag) + 1]


@pytest.mark.parametrize("name,doc", documents(), ids=lambda v: v if isinstance(v, str) else v["kind"])
def test_manifests_validate_against_the_kubernetes_schemas(name, doc):
    kubernetes_validate.validate(doc, K8S_VERSION, strict=True)


def test_an_invalid_manifest_is_caught():
    bad = by_kind("Deployment")[0] | {"spec": {"replicas": "four"}}
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(bad, K8S_VERSION, strict=True)


def test_the_pieces_fit_together():
    (deployment,), (service,) = by_kind("Deployment"), by_kind("Service")
    pod = deployment["spec"]["template"]
    assert service["spec"]["clusterIP"] == "None", "headless: the name resolves to every server pod"
    assert service["spec"]["selector"].items() <= pod["metadata"]["labels"].items()
    server = pod["spec"]["containers"][0]
    port = server["ports"][0]["containerPort"]
    assert f"0.0.0.0:{port}" in server["args"]
    assert server["livenessProbe"]["grpc"]["port"] == port == server["readinessProbe"]["grpc"]["port"]
    assert server["readinessProbe"]["grpc"]["service"] == "tissuescan.v1.TissueScan"
    indexed = job("mact-eval")
    assert indexed["spec"]["completionMode"] == "Indexed"
    container = indexed["spec"]["template"]["spec"]["containers"][0]
    count = {e["name"]: e["value"] for e in container["env"]}["JOB_COMPLETION_COUNT"]
    assert int(count) == indexed["spec"]["completions"]
    servers = container["args"][container["args"].index("--servers") + 1]
    assert servers == f"{service['metadata']['name']}:{service['spec']['ports'][0]['port']}"
    merge = job("mact-eval-merge")
    out = container["args"][container["args"].index("--out") + 1]
    assert f"{out}/shard-*-of-{count}" in merge["spec"]["template"]["spec"]["containers"][0]["args"][0]


def test_the_reproduction_shards_and_its_table_share_one_folder():
    shards = job("mact-reproduce")
    assert shards["spec"]["completionMode"] == "Indexed"
    container = shards["spec"]["template"]["spec"]["containers"][0]
    count = {e["name"]: e["value"] for e in container["env"]}["JOB_COMPLETION_COUNT"]
    assert int(count) == shards["spec"]["completions"] == shards["spec"]["parallelism"]
    table = job_args("mact-reproduce-table")
    assert "--table-only" in table and "--table-only" not in container["args"]
    for flag in ["--preset", "--out", "--archive", "--results"]:
        assert flag_value(table, flag) == flag_value(container["args"], flag), flag
    mounts = lambda j: {m["mountPath"]: m["name"] for m in j["spec"]["template"]["spec"]["containers"][0]["volumeMounts"]}
    claims = lambda j: {v["name"]: v["persistentVolumeClaim"]["claimName"] for v in j["spec"]["template"]["spec"]["volumes"]}
    assert claims(shards) == claims(job("mact-reproduce-table")) and mounts(shards) == mounts(job("mact-reproduce-table"))
    assert flag_value(container["args"], "--out").startswith(next(iter(mounts(shards))))


def flags(args):
    return {a for a in args if a.startswith("--")}


def help_flags(binary, *command):
    text = subprocess.run([binary, *command, "--help"], check=True, capture_output=True, text=True).stdout
    return set(re.findall(r"--[a-z][a-z-]*", text))


def test_the_commands_in_the_manifests_exist():
    tissue_scan = workspace_bin("tissue-scan")
    mact = str(pathlib.Path(tissue_scan).with_name("mact"))
    server = by_kind("Deployment")[0]["spec"]["template"]["spec"]["containers"][0]["args"]
    assert server[:2] == ["tissue-scan", "serve"] and flags(server) <= help_flags(tissue_scan, "serve")
    args = job_args("mact-eval")
    assert args[:2] == ["mact", "eval"] and flags(args) <= help_flags(mact, "eval")
    assert {"--out"} <= help_flags(mact, "eval", "merge")
    sbatch = (DEPLOY / "slurm" / "eval-array.sbatch").read_text()
    assert flags(re.findall(r"--[a-z-]+", sbatch.split("set -euo pipefail")[1])) <= help_flags(mact, "eval")
    reproduce = help_flags(mact, "reproduce")
    assert "--shard" in reproduce, "the shards are read from the environment or --shard"
    for name in ["mact-reproduce", "mact-reproduce-table"]:
        args = job_args(name)
        assert args[:2] == ["mact", "reproduce"] and flags(args) <= reproduce, name
    sbatch = (DEPLOY / "slurm" / "reproduce-array.sbatch").read_text()
    assert flags(re.findall(r"--[a-z-]+", sbatch.split("set -euo pipefail")[1])) <= reproduce
