"""Zenoh security profiles: mutual TLS with a run's own certificate authority, and access
control so that every process may publish only on its own keys.

`make_pki` issues a CA and one certificate per process (CN = the process name: leader, f1..,
sim, shaper, bridge, operator) with the `openssl` command line. `tls_extra` gives a process
its BusConfig insertions; `access_control` is the router's policy: default deny for
publications, each process allowed the keys the key space allots it (agents/wire/keys.py:
an agent its own trajectory/input/setpoint/status keys, the shaper the delivery keys, the sim
the world's keys, the bridge telemetry, the operator the shaper's control key), and to answer
queries on the keys it serves (its own kept messages, agents/runtime/recovery.py); everyone
may subscribe and ask for kept messages. Multicast scouting stays off in every profile.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

from agents import wire
from agents.bus import key_matches
from agents.rendezvous import follower_names

__all__ = ["PKIError", "access_control", "make_pki", "may", "may_put", "process_names",
           "tls_extra"]

# the processes other than agents: their rule's id and the messages it allows on their keys
# (what each serves to queries is its own rule: `_serve`)
_PROCESS_RULES = ((wire.WORLD, "world", ("put",)),
                  (wire.SHAPER, "shaper", ("put",)),
                  (wire.BRIDGE, "bridge", ("put",)),
                  (wire.OPERATOR, "operator", ("put", "query")))


class PKIError(RuntimeError):
    """The certificates could not be made (no openssl, or it failed)."""


def _openssl(*args: str, cwd: Path) -> None:
    try:
        subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True,
                       timeout=60)
    except (OSError, subprocess.SubprocessError) as exc:
        raise PKIError(f"openssl {args[0]} failed: {exc}") from exc


def make_pki(out: Path, names: list[str], days: int = 7, ca_name: str = "rdv-ca") -> Path:
    """A CA (`ca.pem`) and `<name>.pem`/`<name>.key` for each name, in `out`; returns out.

    Certificates carry CN = name and SAN localhost/127.0.0.1, usable by both ends of mTLS.
    Keys are P-256 and never leave `out` (mode 0600).
    """
    out.mkdir(parents=True, exist_ok=True)
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", "ca.key", "-out", "ca.pem", "-days", str(days), "-subj",
             f"/CN={ca_name}", cwd=out)
    ext = out / "leaf.ext"
    ext.write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n"
                   "extendedKeyUsage=serverAuth,clientAuth\n")
    for n in names:
        _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
                 "-keyout", f"{n}.key", "-out", f"{n}.csr", "-subj", f"/CN={n}", cwd=out)
        _openssl("x509", "-req", "-in", f"{n}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                 "-CAcreateserial", "-out", f"{n}.pem", "-days", str(days), "-extfile",
                 str(ext), cwd=out)
        (out / f"{n}.csr").unlink()
    for key in out.glob("*.key"):
        key.chmod(0o600)
    return out


def process_names(followers: int) -> list[str]:
    """Every process of a fleet of `followers`, each a certificate's common name."""
    return [wire.WORLD, wire.SHAPER, wire.BRIDGE, wire.OPERATOR, "leader",
            *follower_names(followers)]


def tls_extra(pki: Path, name: str, listen: bool) -> dict[str, object]:
    """BusConfig.extra for process `name`: its certificate for listening (the router) or
    connecting (every client), the CA, and mutual authentication."""
    side = "listen" if listen else "connect"
    return {"transport/link/tls/root_ca_certificate": str(pki / "ca.pem"),
            "transport/link/tls/enable_mtls": True,
            f"transport/link/tls/{side}_private_key": str(pki / f"{name}.key"),
            f"transport/link/tls/{side}_certificate": str(pki / f"{name}.pem")}


def access_control(followers: int, run: str = "*") -> dict:
    """The router's policy for a run (`run` = "*": any run id): default deny for
    publications; each process may put only on the keys the key space allots it
    (`wire.allotted`); everyone may subscribe and watch liveliness."""
    everything = f"{wire.PREFIX}/{run}/**"
    rules = [
        {"id": "subscribe", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["declare_subscriber", "liveliness_token",
                      "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": [everything]},
        {"id": "forward", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "query", "reply"], "key_exprs": [everything]},
    ]
    rules.append({"id": "ask", "permission": "allow", "flows": ["ingress"],
                  "messages": ["query"], "key_exprs": wire.askable(run)})
    subjects = [{"id": n, "cert_common_names": [n]} for n in process_names(followers)]
    policies = [{"id": "all", "rules": ["subscribe", "forward", "ask"],
                 "subjects": [s["id"] for s in subjects]}]
    for who, rule, messages in _PROCESS_RULES:
        rules.append({"id": rule, "permission": "allow", "flows": ["ingress"],
                      "messages": list(messages), "key_exprs": wire.allotted(who, run)})
        policies.append({"id": who, "rules": [rule, *_serve(who, run, rules)],
                         "subjects": [who]})
    for a in ["leader", *follower_names(followers)]:
        rules.append({"id": f"own-{a}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put"], "key_exprs": wire.allotted(a, run)})
        policies.append({"id": a, "rules": [f"own-{a}", *_serve(a, run, rules)],
                         "subjects": [a]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def _serve(who: str, run: str, rules: list[dict]) -> list[str]:
    """The rule (added to `rules`) that lets `who` answer queries on the keys it serves
    (`wire.served`: its own kept messages); its id, none if it serves nothing."""
    keys = wire.served(who, run)
    if not keys:
        return []
    rules.append({"id": f"serve-{who}", "permission": "allow", "flows": ["ingress"],
                  "messages": ["declare_queryable", "reply"], "key_exprs": keys})
    return [f"serve-{who}"]


def may(policy: dict, subject: str, message: str, key: str) -> bool:
    """Whether the router's `policy` lets `subject` (a certificate's common name) send
    `message` ("put", "query", "declare_queryable", "reply") on the concrete `key`: an allow
    rule of one of its policies covers the key for it."""
    rules = {r["id"]: r for r in policy["rules"]}
    for p in policy["policies"]:
        if subject not in p["subjects"]:
            continue
        for rid in p["rules"]:
            r = rules[rid]
            if (r["permission"] == "allow" and "ingress" in r["flows"]
                    and message in r["messages"]
                    and any(key_matches(e, key) for e in r["key_exprs"])):
                return True
    return False


def may_put(policy: dict, subject: str, key: str) -> bool:
    """Whether the router's `policy` lets `subject` put on the concrete `key`."""
    return may(policy, subject, "put", key)
