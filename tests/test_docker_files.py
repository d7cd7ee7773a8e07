"""docker/: the compose files, Dockerfiles and scripts, checked without a Docker engine.

Compose files are parsed with PyYAML (a dependency of flwr); every command is parsed by the
installed Flower CLI's own argument parser, so a flag that Flower 1.42 does not know fails here.
The default compose file is the secure one (TLS, SuperNode and SuperExec authentication, host
networking on 127.0.0.1); compose.insecure.yml is the explicit plain-HTTP overlay. The stack itself
is brought up by docker/e2e.sh (docs/deployment.md gives its result and time).
"""

from __future__ import annotations

import os
import re
import shutil
import stat
import subprocess
import tomllib
from pathlib import Path

import pytest
import yaml
from flwr.common.config import parse_config_args
from flwr.supercore.cli.flower_superexec import _parse_args as superexec_parser
from flwr.superlink.cli.flower_superlink import (
    _parse_args_run_superlink as superlink_parser,
)
from flwr.supernode.cli.flower_supernode import (
    _parse_args_run_supernode as supernode_parser,
)

REPO = Path(__file__).resolve().parents[1]
DOCKER = REPO / "docker"
FLWR_VERSION = "1.42.0"
NUM_ROBOTS = 7
ROBOTS = range(NUM_ROBOTS)

_VARIABLE = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


def _defaults(text: str) -> str:
    """Replace ``${VAR:-default}`` with its default (what compose does with VAR unset)."""
    def substitute(match: re.Match) -> str:
        if match.group(2) is None:
            raise AssertionError(f"variable {match.group(1)} has no default in {text!r}")
        return match.group(2)
    return _VARIABLE.sub(substitute, text)


def _load(name: str) -> dict:
    return yaml.safe_load((DOCKER / name).read_text())


@pytest.fixture(scope="module")
def base() -> dict:
    return _load("compose.yml")["services"]


@pytest.fixture(scope="module")
def insecure(base) -> dict:
    return _merged(base, _load("compose.insecure.yml")["services"])


def _merged(base: dict, overlay: dict) -> dict:
    """Services after ``docker compose -f compose.yml -f OVERLAY``: commands replaced, volumes
    merged by container path."""
    services = {}
    for name, service in base.items():
        merged = dict(service)
        extra = overlay.get(name, {})
        if "command" in extra:
            merged["command"] = extra["command"]
        volumes = {_mount(v)[1]: v for v in service.get("volumes", [])}
        volumes.update({_mount(v)[1]: v for v in extra.get("volumes", [])})
        merged["volumes"] = list(volumes.values())
        services[name] = merged
    return services


def _mount(volume: str) -> tuple[str, str, str]:
    """(source, target, mode) of a short-syntax volume."""
    parts = _defaults(volume).split(":")
    assert len(parts) in (2, 3), volume
    return parts[0], parts[1], parts[2] if len(parts) == 3 else "rw"


def _option(command: list[str], flag: str) -> str:
    assert command.count(flag) == 1, f"{flag} not exactly once in {command}"
    return _defaults(str(command[command.index(flag) + 1]))


def _parser_for(name: str):
    if name == "superlink":
        return superlink_parser()
    if name.startswith("supernode-"):
        return supernode_parser()
    assert name.startswith("superexec"), name
    return superexec_parser()


# ---------------------------------------------------------------- Dockerfiles and build contexts
def _dockerfile_from(path: Path) -> str:
    """The FROM image of a Dockerfile with its ARG defaults filled in."""
    args: dict[str, str] = {}
    for line in path.read_text().splitlines():
        if line.startswith("ARG ") and "=" in line:
            key, value = line[4:].split("=", 1)
            args[key.strip()] = value.strip()
        if line.startswith("FROM "):
            return re.sub(r"\$\{(\w+)\}", lambda m: args[m.group(1)], line.split()[1])
    raise AssertionError(f"{path} has no FROM")


def _copy_sources(path: Path) -> list[str]:
    sources = []
    for line in path.read_text().splitlines():
        if line.startswith("COPY "):
            words = [w for w in line.split()[1:] if not w.startswith("--")]
            sources += words[:-1]
    return sources


PROJECT_DOCKERFILES = [
    ("superexec.Dockerfile", f"flwr/superexec:{FLWR_VERSION}"),
    ("supernode.Dockerfile", f"flwr/supernode:{FLWR_VERSION}-py3.13-ubuntu24.04"),
    ("superlink.Dockerfile", f"flwr/superlink:{FLWR_VERSION}"),
]


@pytest.mark.parametrize("dockerfile, image", PROJECT_DOCKERFILES)
def test_dockerfiles_take_their_base_as_an_argument_defaulting_to_the_official_image(dockerfile, image):
    path = DOCKER / dockerfile
    assert _dockerfile_from(path) == image
    text = path.read_text()
    assert f"ARG BASE_IMAGE={image}\nFROM ${{BASE_IMAGE}}\n" in text
    for source in _copy_sources(path):  # the build context is the repository root
        assert (REPO / source).exists(), f"{dockerfile}: COPY {source} does not exist"
    if dockerfile != "superlink.Dockerfile":
        assert "ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu" in text
        assert "ARG TORCH_VERSION=2.13.0" in text
        assert "install-project.sh" in text
        # what the project's pyproject needs to build (readme) and install (strategies)
        assert {"pyproject.toml", "README.md", "strategies", "mtf_grasp_app"} <= set(_copy_sources(path))
        assert "/models" in text  # the mount point of a robot's delivered models, owned by app


def _docker_ignored(path: str) -> bool:
    """Whether the root .dockerignore keeps ``path`` out of the build context (its simple form:
    ``*`` then ``!kept`` entries, then extra exclusions)."""
    rules = [line.strip() for line in (REPO / ".dockerignore").read_text().splitlines()
             if line.strip() and not line.startswith("#")]
    ignored = False
    for rule in rules:
        negated, pattern = rule.startswith("!"), rule.lstrip("!").rstrip("/")
        if pattern == "*" or path == pattern or path.startswith(pattern + "/"):
            ignored = not negated
    return ignored


def test_build_context_holds_what_the_images_copy_and_not_the_virtual_environment():
    for dockerfile, _ in PROJECT_DOCKERFILES:
        for source in _copy_sources(DOCKER / dockerfile):
            assert not _docker_ignored(source), f"{dockerfile}: COPY {source} is in .dockerignore"
    for heavy in (".venv", ".git", "outputs", "tests", "docs"):
        assert _docker_ignored(heavy), heavy


def test_e2e_base_stands_in_for_flowers_images():
    text = (DOCKER / "e2e-base.Dockerfile").read_text()
    assert "ARG DEBIAN_IMAGE=" in text and "FROM ${DEBIAN_IMAGE}" in text
    assert "--uid 49999" in text and "useradd" in text  # Flower's images' user
    assert 'flwr==${FLWR_VERSION}' in text and "ARG FLWR_VERSION=1.42.0" in text
    assert "USER app" in text and "PATH=/python/venv/bin" in text


def test_torch_pin_matches_pyproject():
    dependencies = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    torch = next(d for d in dependencies if d.startswith("torch"))
    assert "<=2.13.0" in torch  # the images install exactly 2.13.0 first


def _run_install_script(tmp_path: Path, **env_changes: str) -> tuple[list[str], Path]:
    """Run install-project.sh with a stand-in ``python`` that records what it is asked to do."""
    src = tmp_path / "src"
    (src / "strategies").mkdir(parents=True)
    shutil.copy(REPO / "pyproject.toml", src / "pyproject.toml")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    fake = bin_dir / "python"
    fake.write_text(f"""#!/bin/sh
echo "$*" >> {tmp_path}/calls
for arg in "$@"; do
  if [ -f "$arg/pyproject.toml" ]; then cp "$arg/pyproject.toml" {tmp_path}/installed.toml; fi
done
""")
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", **env_changes}
    if "TORCH_INDEX_URL" not in env_changes:
        env.pop("TORCH_INDEX_URL", None)
    result = subprocess.run(["sh", str(DOCKER / "install-project.sh"), str(src)], env=env,
                            check=False, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    return (tmp_path / "calls").read_text().splitlines(), src


def test_install_script_installs_cpu_torch_then_strategies_then_the_project(tmp_path):
    calls, src = _run_install_script(tmp_path)
    assert calls[0] == ("-m pip install --no-cache-dir --no-deps torch==2.13.0 "
                        "--index-url https://download.pytorch.org/whl/cpu")
    assert calls[1] == "-m pip install --no-cache-dir torch==2.13.0"  # torch's own requirements
    assert calls[2] == f"-m pip install --no-cache-dir {src}/strategies"
    assert calls[3] == f"-m pip install --no-cache-dir {src}"
    assert calls[4].startswith("-c import flwr, torch, mtf_grasp_app.client_app")
    installed = tomllib.loads((tmp_path / "installed.toml").read_text())["project"]["dependencies"]
    original = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert installed == [d for d in original if not d.startswith(("flwr", "ray"))]
    assert any(d.startswith("torch") for d in installed)
    assert not src.exists()  # the sources are removed from the image layer


def test_install_script_trusts_a_plain_http_torch_index_for_torch_only(tmp_path):
    calls, _ = _run_install_script(tmp_path, TORCH_INDEX_URL="http://127.0.0.1:18765/simple")
    assert calls[0].endswith("--index-url http://127.0.0.1:18765/simple --trusted-host 127.0.0.1")
    assert "--trusted-host" not in " ".join(calls[1:])


# ---------------------------------------------------------------- compose.yml: the secure default
def _robot_port(services: dict, i: int) -> str:
    return _option(services[f"supernode-{i}"]["command"], "--port")


def test_compose_has_superlink_serverapp_superexec_and_seven_robot_pairs(base):
    expected = {"superlink", "superexec-serverapp"}
    expected |= {f"supernode-{i}" for i in ROBOTS} | {f"superexec-{i}" for i in ROBOTS}
    assert set(base) == expected


def test_compose_images_build_on_official_bases_unless_told_otherwise(base):
    for name, service in base.items():
        image = _defaults(service["image"])
        if "build" in service:
            build = service["build"]
            context = (DOCKER / build["context"]).resolve()
            assert context == REPO, f"{name}: build context {context}"
            assert (context / build["dockerfile"]).is_file(), name
            assert image.startswith("mtf-grasp-"), name
            assert _defaults(build["args"]["BASE_IMAGE"]).startswith("flwr/"), name
            assert build["network"] == "host", name
        else:
            assert image == f"flwr/supernode:{FLWR_VERSION}", name  # stock image, nothing added
            assert service["image"].startswith("${SUPERNODE_IMAGE:-"), name
            assert service["entrypoint"] == ["flower-supernode"], name  # whatever the image's entrypoint
        for dependency in service.get("depends_on", []):
            assert dependency in base, f"{name} depends on unknown {dependency}"
    assert base["superexec-serverapp"]["build"]["dockerfile"] == "docker/superexec.Dockerfile"
    assert base["superlink"]["build"]["dockerfile"] == "docker/superlink.Dockerfile"
    assert _defaults(base["superlink"]["build"]["args"]["BASE_IMAGE"]) == f"flwr/superlink:{FLWR_VERSION}"
    serverapp_base = _defaults(base["superexec-serverapp"]["build"]["args"]["BASE_IMAGE"])
    assert serverapp_base == f"flwr/superexec:{FLWR_VERSION}"
    for i in ROBOTS:
        assert base[f"superexec-{i}"]["image"] == base["superexec-serverapp"]["image"]


def _check_loopback_layout(services: dict) -> None:
    """Host networking, one SuperLink port, each robot's SuperExec at its own SuperNode on 127.0.0.1."""
    link = services["superlink"]["command"]
    port = _option(link, "--port")
    for name, service in services.items():
        assert service["network_mode"] == "host", name
        assert "ports" not in service, name  # nothing published: the host's network, bound addresses only
    assert _option(services["superexec-serverapp"]["command"], "--runtime-api-address") == f"127.0.0.1:{port}"
    robot_ports = []
    for i in ROBOTS:
        node = services[f"supernode-{i}"]["command"]
        assert _option(node, "--superlink") == f"127.0.0.1:{port}"
        assert _option(node, "--isolation") == "process"
        assert _option(node, "--host") == "127.0.0.1"  # its Runtime API never leaves the machine
        robot_ports.append(_robot_port(services, i))
        runtime = _option(services[f"superexec-{i}"]["command"], "--runtime-api-address")
        assert runtime == f"127.0.0.1:{robot_ports[-1]}"
        assert f"supernode-{i}" in services[f"superexec-{i}"]["depends_on"]
    assert len(set(robot_ports + [port])) == NUM_ROBOTS + 1
    assert _option(link, "--isolation") == "process"


def _check_node_configs(services: dict) -> None:
    configs = [parse_config_args([_option(services[f"supernode-{i}"]["command"], "--node-config")])
               for i in ROBOTS]
    assert [c["partition-id"] for c in configs] == list(ROBOTS)
    assert {c["num-partitions"] for c in configs} == {NUM_ROBOTS}
    assert {c["data-dir"] for c in configs} == {"/data"}
    assert {c["model-dir"] for c in configs} == {"/models"}  # where each robot keeps the delivered model


def _check_commands_parse(services: dict) -> None:
    for name, service in services.items():
        parser = _parser_for(name)
        try:
            parser.parse_args([_defaults(str(a)) for a in service["command"]])
        except SystemExit as exit_:  # argparse's way of saying a flag or value is wrong
            raise AssertionError(f"{name}: Flower {FLWR_VERSION} rejects {service['command']}") from exit_


def test_compose_is_host_networking_on_loopback_with_one_superlink_port(base):
    _check_loopback_layout(base)
    assert _option(base["superlink"]["command"], "--host") == "127.0.0.1"  # SUPERLINK_HOST opens it
    link = base["superlink"]["command"]
    assert link[link.index("--host") + 1] == "${SUPERLINK_HOST:-127.0.0.1}"


def test_compose_node_configs_give_partition_ids_data_and_model_folders(base):
    _check_node_configs(base)


def test_compose_commands_are_valid_flower_commands(base):
    _check_commands_parse(base)


def test_compose_default_is_tls_with_supernode_and_superexec_authentication(base):
    link = base["superlink"]
    mounts = {_mount(v)[1]: _mount(v) for v in link["volumes"]}
    assert "--insecure" not in link["command"] and "--enable-supernode-auth" in link["command"]
    assert "--disable-runtime-dependency-installation" in link["command"]
    for flag, file in (("--ssl-ca-certfile", "ca.crt"), ("--ssl-certfile", "server.pem"),
                       ("--ssl-keyfile", "server.key")):
        target = _option(link["command"], flag)
        assert mounts[target][0] == f"./certs/{file}" and mounts[target][2] == "ro"
    for name in ("superexec-serverapp", *(f"supernode-{i}" for i in ROBOTS)):
        command = base[name]["command"]
        mounts = {_mount(v)[1]: _mount(v) for v in base[name]["volumes"]}
        assert "--insecure" not in command, name  # every client of the SuperLink verifies its certificate
        assert mounts[_option(command, "--root-certificates")][0] == "./certs/ca.crt", name
    for i in ROBOTS:
        command = base[f"supernode-{i}"]["command"]
        mounts = {_mount(v)[1]: _mount(v) for v in base[f"supernode-{i}"]["volumes"]}
        assert mounts[_option(command, "--auth-supernode-private-key")][0] == f"./keys/supernode-{i}"
        # a robot's SuperExec reaches its SuperNode on loopback only, in plain HTTP but authenticated
        assert "--insecure" in base[f"superexec-{i}"]["command"]
    assert not any(m[0].endswith("ca.key") for s in base.values() for m in map(_mount, s.get("volumes", [])))


def _secret_of(service: dict) -> str:
    """The host file a service passes as --superexec-auth-secret-file."""
    target = _option(service["command"], "--superexec-auth-secret-file")
    (source,) = [_mount(v)[0] for v in service["volumes"] if _mount(v)[1] == target]
    assert _mount(next(v for v in service["volumes"] if _mount(v)[1] == target))[2] == "ro"
    return source


def test_every_superexec_link_shares_its_own_secret(base):
    pairs = [("superlink", "superexec-serverapp")] + [(f"supernode-{i}", f"superexec-{i}") for i in ROBOTS]
    secrets = []
    for server, client in pairs:
        assert _secret_of(base[server]) == _secret_of(base[client]), (server, client)
        secrets.append(_secret_of(base[server]))
    assert len(set(secrets)) == len(pairs)  # one robot's secret opens no other robot's SuperNode
    assert {Path(s).name for s in secrets} == {"superexec-serverapp", *(f"superexec-{i}" for i in ROBOTS)}


def test_each_robot_has_its_own_read_only_data_and_writable_model_volume(base):
    sources = []
    declared = set(_load("compose.yml").get("volumes", {}))
    for i in ROBOTS:
        mounts = {_mount(v)[1]: _mount(v) for v in base[f"superexec-{i}"]["volumes"]}
        assert mounts["/data"][2] == "ro" and mounts["/data"][0].endswith(f"robot-{i}")
        assert mounts["/models"] == (f"models-{i}", "/models", "rw")
        sources.append(mounts["/data"][0])
    assert len(set(sources)) == NUM_ROBOTS
    server = {_mount(v)[1]: _mount(v) for v in base["superexec-serverapp"]["volumes"]}
    assert server["/data"][2] == "ro" and server["/data"][0] not in sources
    assert "/results" in server
    for service in base.values():
        for volume in service.get("volumes", []):
            source = _mount(volume)[0]
            if not source.startswith((".", "/")):
                assert source in declared, f"named volume {source} is not declared"


# ---------------------------------------------------------------- the insecure overlay
def test_insecure_overlay_only_names_existing_services(base):
    overlay = _load("compose.insecure.yml")["services"]
    assert set(overlay) == set(base)


def test_insecure_overlay_is_plain_http_on_loopback_only(insecure):
    _check_loopback_layout(insecure)
    _check_node_configs(insecure)
    _check_commands_parse(insecure)
    assert _option(insecure["superlink"]["command"], "--host") == "127.0.0.1"
    assert "SUPERLINK_HOST" not in " ".join(map(str, insecure["superlink"]["command"]))  # no way to open it
    for name, service in insecure.items():
        command = service["command"]
        assert "--insecure" in command, name
        for flag in ("--enable-supernode-auth", "--auth-supernode-private-key", "--superexec-auth-secret-file",
                     "--ssl-certfile", "--root-certificates"):
            assert flag not in command, (name, flag)
        for source, target, _ in map(_mount, service.get("volumes", [])):
            if target.startswith(("/certs", "/keys", "/secrets")):
                assert source == "/dev/null", (name, target)  # needs no secret on the host


# ---------------------------------------------------------------- the scripts that make the secrets
def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _secret_mounts(services: dict, folder: str) -> set[str]:
    return {Path(_mount(v)[0]).name for s in services.values() for v in s.get("volumes", [])
            if _mount(v)[0].startswith(f"./{folder}/")}


def test_certs_script_writes_the_files_compose_mounts(tmp_path, base):
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    out = tmp_path / "certs"
    env = {k: v for k, v in os.environ.items() if k not in ("SUPERLINK_SAN", "KEY_ALG", "KEY_BITS", "FORCE",
                                                             "KEY_OWNER")}
    result = subprocess.run(["bash", str(DOCKER / "certs.sh"), str(out)], env=env, check=False, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    mounted = _secret_mounts(base, "certs")
    assert mounted == {"ca.crt", "server.pem", "server.key"}
    assert all((out / name).is_file() for name in mounted)
    assert _mode(out / "ca.key") == _mode(out / "server.key") == 0o600  # private keys: owner only
    assert _mode(out) == 0o700
    verify = subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.crt"), str(out / "server.pem")],
                            check=False, capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    san = subprocess.run(["openssl", "x509", "-in", str(out / "server.pem"), "-noout", "-ext", "subjectAltName"],
                         check=False, capture_output=True, text=True, timeout=60).stdout
    # the address every client in compose uses (host networking), and localhost for `flwr`
    host = _option(base["supernode-0"]["command"], "--superlink").split(":")[0]
    assert host == "127.0.0.1" and "IP Address:127.0.0.1" in san and "DNS:localhost" in san
    key = subprocess.run(["openssl", "pkey", "-in", str(out / "server.key"), "-noout", "-text"],
                         check=False, capture_output=True, text=True, timeout=60).stdout
    assert "ASN1 OID: secp384r1" in key  # the default: ECDSA P-384
    again = subprocess.run(["bash", str(DOCKER / "certs.sh"), str(out)], env=env, check=False, capture_output=True,
                           text=True, timeout=60)
    assert again.returncode != 0 and "FORCE=1" in again.stderr  # never overwrites silently
    wrong = subprocess.run(["bash", str(DOCKER / "certs.sh"), str(tmp_path / "other")],
                           env={**env, "KEY_ALG": "dsa"}, check=False, capture_output=True, text=True, timeout=60)
    assert wrong.returncode != 0 and "KEY_ALG must be ec or rsa" in wrong.stderr


def test_node_keys_script_writes_the_keys_compose_mounts(tmp_path, base):
    if shutil.which("ssh-keygen") is None:
        pytest.skip("ssh-keygen not installed")
    from cryptography.hazmat.primitives.serialization import (
        load_ssh_private_key,
        load_ssh_public_key,
    )

    out = tmp_path / "keys"
    result = subprocess.run(["bash", str(DOCKER / "node-keys.sh"), str(out), str(NUM_ROBOTS)],
                            check=False, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert _secret_mounts(base, "keys") == {f"supernode-{i}" for i in ROBOTS}
    for i in ROBOTS:
        private = load_ssh_private_key((out / f"supernode-{i}").read_bytes(), None)
        public = load_ssh_public_key((out / f"supernode-{i}.pub").read_bytes())
        assert private.curve.name == public.curve.name == "secp384r1"  # what Flower 1.42 accepts
        assert _mode(out / f"supernode-{i}") == 0o600


def test_superexec_secrets_script_writes_one_private_secret_per_link(tmp_path, base):
    out = tmp_path / "secrets"
    env = {k: v for k, v in os.environ.items() if k not in ("FORCE", "KEY_OWNER")}
    result = subprocess.run(["bash", str(DOCKER / "superexec-secrets.sh"), str(out), str(NUM_ROBOTS)], env=env,
                            check=False, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    names = _secret_mounts(base, "secrets")
    assert names == {"superexec-serverapp", *(f"superexec-{i}" for i in ROBOTS)}
    values = set()
    for name in names:
        text = (out / name).read_text()
        assert re.fullmatch(r"[0-9a-f]{64}", text), name  # 32 random bytes, hex, no newline
        assert _mode(out / name) == 0o600
        values.add(text)
    assert len(values) == len(names) and _mode(out) == 0o700
    again = subprocess.run(["bash", str(DOCKER / "superexec-secrets.sh"), str(out)], env=env, check=False,
                           capture_output=True, text=True, timeout=60)
    assert again.returncode != 0 and "FORCE=1" in again.stderr


@pytest.mark.skipif(os.geteuid() != 0, reason="chown to another user needs root")
def test_key_owner_hands_every_private_file_to_the_images_user(tmp_path):
    env = {**os.environ, "KEY_OWNER": "49999:49999"}
    env.pop("FORCE", None)
    if shutil.which("openssl") is None or shutil.which("ssh-keygen") is None:
        pytest.skip("openssl or ssh-keygen not installed")
    for script, args in (("certs.sh", [str(tmp_path / "certs")]), ("node-keys.sh", [str(tmp_path / "keys"), "1"]),
                         ("superexec-secrets.sh", [str(tmp_path / "secrets"), "1"])):
        result = subprocess.run(["bash", str(DOCKER / script), *args], env=env, check=False, capture_output=True,
                                text=True, timeout=120)
        assert result.returncode == 0, result.stderr
    private = [tmp_path / "certs" / "server.key", tmp_path / "keys" / "supernode-0",
               tmp_path / "secrets" / "superexec-serverapp", tmp_path / "secrets" / "superexec-0"]
    for path in private:
        assert (path.stat().st_uid, path.stat().st_gid, _mode(path)) == (49999, 49999, 0o600), path
    assert (tmp_path / "certs" / "ca.key").stat().st_uid == os.geteuid()  # the CA key stays the operator's


def test_generated_secrets_are_ignored_by_git():
    ignored = (DOCKER / ".gitignore").read_text().split()
    assert {"certs/", "keys/", "secrets/", "robot-data/", "server-data/"} <= set(ignored)


# ---------------------------------------------------------------- docker/e2e.sh and the guide
def test_e2e_script_is_valid_bash_and_matches_compose(base):
    script = DOCKER / "e2e.sh"
    text = script.read_text()
    assert subprocess.run(["bash", "-n", str(script)], check=False, timeout=30).returncode == 0
    ports = re.search(r"robot_ports=\(([\d ]+)\)", text).group(1).split()
    assert ports == [_robot_port(base, i) for i in ROBOTS]  # it checks these are free before starting
    for needle in ("conf/quick.toml", "docker/compose.yml", "finished:completed", "--volumes", "supernode register",
                   "superexec-secrets.sh", "node-keys.sh", "certs.sh", "KEY_OWNER=49999:49999", "mtf-grasp predict",
                   "SUPERLINK_HOST=127.0.0.1"):
        assert needle in text, needle
    assert "compose.insecure.yml" not in text  # it runs the secure default
    assert "0.0.0.0" not in text


def test_ci_wrapper_installs_starts_and_stops_only_its_own_dockerd():
    script = DOCKER / "e2e-ci.sh"
    text = script.read_text()
    assert subprocess.run(["bash", "-n", str(script)], check=False, timeout=30).returncode == 0
    assert 'bash "$here/e2e.sh"' in text
    assert "--bridge=none" in text and "--iptables=false" in text  # host networking only
    assert 'kill "$dockerd_pid"' in text and "pkill" not in text and "killall" not in text
    for package in ("docker.io", "docker-compose", "mmdebstrap"):
        assert package in text


def test_compose_and_docs_agree_on_commands():
    """The guide quotes the compose invocation and the scripts that exist."""
    guide = (REPO / "docs" / "deployment.md").read_text()
    for needle in ("docker/compose.yml", "docker/compose.insecure.yml", "docker/certs.sh", "docker/node-keys.sh",
                   "docker/superexec-secrets.sh", "docker/e2e.sh", "flwr supernode register"):
        assert needle in guide
    assert "compose.tls.yml" not in guide
    for script in re.findall(r"docker/[\w.-]+\.(?:sh|yml|Dockerfile)", guide):
        assert (REPO / script).is_file(), f"docs/deployment.md names {script}, which does not exist"
