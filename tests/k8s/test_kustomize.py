"""docker/k8s rendered by ``kubectl kustomize`` and the rendered objects checked (marker ``k8s``).

No cluster is reachable here: nothing is applied. ``.ci/run`` installs kubectl when it is missing, so
this test fails rather than skips without it. The checks live in :func:`problems`, which must also
find the faults of a deliberately broken copy.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from service.settings import ENV_PREFIX, ServiceSettings
from tests.support import REPO

pytestmark = pytest.mark.k8s

K8S = REPO / "docker" / "k8s"
KINDS = {"ConfigMap", "Service", "Deployment", "HorizontalPodAutoscaler", "PodDisruptionBudget"}


def render(path: Path) -> list[dict]:
    kubectl = shutil.which("kubectl")
    assert kubectl, "kubectl is not on PATH (.ci/run installs it: apt-get install kubectl)"
    res = subprocess.run([kubectl, "kustomize", str(path)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return [d for d in yaml.safe_load_all(res.stdout) if d]


def _one(objs: list[dict], kind: str) -> dict:
    found = [o for o in objs if o["kind"] == kind]
    assert len(found) == 1, f"{len(found)} {kind} objects"
    return found[0]


def _cpu(value) -> float:
    s = str(value)
    return float(s[:-1]) / 1000 if s.endswith("m") else float(s)


def _image_uid() -> int:
    m = re.search(r"^USER\s+(\d+)", (REPO / "docker" / "Dockerfile").read_text(), re.M)
    assert m, "the Dockerfile has no numeric USER"
    return int(m.group(1))


def problems(objs: list[dict]) -> list[str]:
    """Everything the manifests promise (docs/SCALING.md), as a list of broken promises."""
    out: list[str] = []
    kinds = {o["kind"] for o in objs}
    if not KINDS <= kinds:
        return [f"missing kinds {sorted(KINDS - kinds)}"]
    cm, dep, svc = _one(objs, "ConfigMap"), _one(objs, "Deployment"), _one(objs, "Service")
    hpa, pdb = _one(objs, "HorizontalPodAutoscaler"), _one(objs, "PodDisruptionBudget")
    settings_env = cm["data"]
    fields = {ENV_PREFIX + name.upper() for name in ServiceSettings.model_fields}
    if unknown := sorted(set(settings_env) - fields):
        out.append(f"ConfigMap keys that are no setting: {unknown}")
    try:
        settings = ServiceSettings(**{k[len(ENV_PREFIX):].lower(): v for k, v in settings_env.items()})
    except Exception as exc:  # pydantic's own message names the field
        return out + [f"ConfigMap settings invalid: {exc}"]

    pod = dep["spec"]["template"]["spec"]
    labels = dep["spec"]["template"]["metadata"]["labels"]
    if dep["spec"]["selector"]["matchLabels"] != labels:
        out.append("Deployment selector != pod labels")
    (c,) = pod["containers"]
    if pod.get("enableServiceLinks") is not False:
        out.append("enableServiceLinks must be false (a Service named stereo-rcnn sets STEREO_RCNN_PORT)")
    psc, csc = pod.get("securityContext", {}), c.get("securityContext", {})
    if psc.get("runAsNonRoot") is not True:
        out.append("runAsNonRoot is not true")
    if psc.get("runAsUser") != _image_uid():
        out.append(f"runAsUser {psc.get('runAsUser')} is not the image's uid {_image_uid()}")
    if csc.get("readOnlyRootFilesystem") is not True:
        out.append("readOnlyRootFilesystem is not true")
    if csc.get("allowPrivilegeEscalation") is not False:
        out.append("allowPrivilegeEscalation is not false")
    if "ALL" not in csc.get("capabilities", {}).get("drop", []):
        out.append("capabilities are not all dropped")
    refs = [e.get("configMapRef", {}).get("name") for e in c.get("envFrom", [])]
    if cm["metadata"]["name"] not in refs:
        out.append(f"the container does not read the ConfigMap {cm['metadata']['name']} ({refs})")
    ports = {p["name"]: p["containerPort"] for p in c.get("ports", [])}
    if ports.get("http") != settings.port:
        out.append(f"containerPort http {ports.get('http')} != STEREO_RCNN_PORT {settings.port}")
    for probe, path in (("livenessProbe", "/healthz"), ("readinessProbe", "/readyz"), ("startupProbe", "/readyz")):
        got = c.get(probe, {}).get("httpGet", {})
        if got.get("path") != path or got.get("port") not in ("http", settings.port):
            out.append(f"{probe} is not GET {path} on the http port: {got}")
    startup = c.get("startupProbe", {})
    if startup.get("periodSeconds", 10) * startup.get("failureThreshold", 3) < 60:
        out.append("the startup probe allows the model load less than 60 s")
    mounts = {m["mountPath"] for m in c.get("volumeMounts", [])}
    if "/tmp" not in mounts:
        out.append("no writable /tmp on a read-only root (uploads spool there)")
    res = c.get("resources", {})
    req, lim = res.get("requests", {}), res.get("limits", {})
    threads = settings.workers * settings.threads
    if not ("cpu" in req and "cpu" in lim and _cpu(req["cpu"]) == _cpu(lim["cpu"]) == threads):
        out.append(f"CPU requests/limits {req.get('cpu')}/{lim.get('cpu')} != workers x threads = {threads}")
    if "memory" not in req or "memory" not in lim:
        out.append("memory requests/limits missing")

    if svc["spec"]["selector"] != labels:
        out.append("Service selector != pod labels")
    if [p["targetPort"] for p in svc["spec"]["ports"]] != ["http"]:
        out.append("Service does not target the http port")
    target = hpa["spec"]["scaleTargetRef"]
    if (target["kind"], target["name"]) != ("Deployment", dep["metadata"]["name"]):
        out.append(f"HPA targets {target}")
    if not 1 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]:
        out.append("HPA bounds")
    if pdb["spec"]["selector"]["matchLabels"] != labels:
        out.append("PDB selector != pod labels")
    if not 1 <= pdb["spec"].get("minAvailable", 0) < hpa["spec"]["minReplicas"]:
        out.append("PDB minAvailable must be >= 1 and below the HPA minimum (or no node could drain)")
    return out


def test_base_renders_and_keeps_its_promises() -> None:
    objs = render(K8S)
    assert {o["kind"] for o in objs} == KINDS
    assert problems(objs) == []


def test_model_volume_overlay() -> None:
    objs = render(K8S / "overlays" / "model-volume")
    assert problems([o for o in objs if o["kind"] != "PersistentVolumeClaim"]) == []
    pvc = _one(objs, "PersistentVolumeClaim")
    cm, dep = _one(objs, "ConfigMap"), _one(objs, "Deployment")
    base_cm = _one(render(K8S), "ConfigMap")
    assert {k: v for k, v in cm["data"].items() if k != "STEREO_RCNN_MODEL"} == base_cm["data"]
    pod = dep["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    mount = next(m for m in c["volumeMounts"] if m["name"] == "models")
    assert mount.get("readOnly") is True
    assert cm["data"]["STEREO_RCNN_MODEL"].startswith(mount["mountPath"].rstrip("/") + "/")
    volume = next(v for v in pod["volumes"] if v["name"] == "models")
    assert volume["persistentVolumeClaim"]["claimName"] == pvc["metadata"]["name"]


def test_the_checks_find_a_broken_copy(tmp_path: Path) -> None:
    broken = tmp_path / "k8s"
    shutil.copytree(K8S, broken)
    dep = broken / "base" / "deployment.yaml"
    text = dep.read_text()
    for old, new in (("runAsNonRoot: true", "runAsNonRoot: false"), ('limits: {cpu: "2"', 'limits: {cpu: "1"'),
                     ("path: /readyz, port: http}\n            periodSeconds: 5", "path: /, port: http}\n"
                                                                                  "            periodSeconds: 5"),
                     ("enableServiceLinks: false", "enableServiceLinks: true")):
        assert old in text, old
        text = text.replace(old, new)
    dep.write_text(text)
    found = "\n".join(problems(render(broken)))
    for word in ("runAsNonRoot", "CPU requests/limits", "readinessProbe", "enableServiceLinks"):
        assert word in found, found
