"""Zenoh security: a CA, one certificate per service, and the router's access rules.

``flexhil security init --profile P`` (and ``flexhil up`` / ``demo`` on first use, through
:func:`ensure_material`) writes, under the profile's security directory (default
``~/.config/flexhil/security/<profile>/``, ``security.dir`` in the profile)::

    ca.pem  ca.key                 the certificate authority (ca.key 0600; never leaves here)
    certs/<cn>.pem keys/<cn>.key   one per identity (keys 0600); cn = <service>.<vehicle>
    zenoh/<service>.json5          that service's Zenoh client config (TLS + limits)
    zenoh/router.json5             the router's config: mTLS listener + access_control
    manifest.json                  what was generated from what (regenerated when it changes)

The access rules are Zenoh's own ``access_control`` (default deny; ``cert_common_names``
subjects), derived from the topic table (:mod:`common.topics`) and the services' specs
(:class:`common.spec.ServiceSpec`): a service may put what its spec publishes, declare
subscribers on and receive what it subscribes, query what it queries, declare a queryable on and
reply to what it answers, and declare its own ``alive/<name>`` token.  Nothing else passes the
router.  The keys never enter git (they live outside the checkout, and ``.gitignore`` lists
``*.key`` besides).

This module has no Zenoh import: it writes JSON and PEM files; :mod:`common.bus` loads them.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import ipaddress
import json
import logging
import os
import stat
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from common import keys, topics
from common.errors import SecurityError

log = logging.getLogger(__name__)

#: Default root of the per-profile material (``$XDG_CONFIG_HOME/flexhil/security``).
def default_root() -> Path:
    """``$XDG_CONFIG_HOME/flexhil/security`` (``~/.config/flexhil/security``)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "flexhil" / "security"


#: Common name of the router's certificate (also a DNS SAN of it).
ROUTER_CN = "router"
#: Validity of generated certificates, days (rotate with ``flexhil security init --force``).
VALID_DAYS = 825
#: Bump when the layout or the rule derivation changes: regenerates configs (not the keys).
FORMAT = 1
#: Zenoh's defragmentation limit (``transport/link/rx/max_message_size``) above the largest
#: per-topic cap: what a single message may cost a receiver before flexhil sees it.
RX_MARGIN_BYTES = 64 * 1024

Mode = Literal["off", "mtls"]


class SecurityConfig(BaseModel):
    """The profile's ``security`` section.

    Attributes
    ----------
    mode
        ``off``: plain TCP (the ``sim`` default, loopback only); ``mtls``: every link is TLS with
        client certificates from the profile's CA, and the router enforces the access rules.
    dir
        Where the material lives (default ``~/.config/flexhil/security/<profile>``).
    interface
        Address the router listens on (``tls/<interface>:<port>``); never ``0.0.0.0``.
    port
        Router port.
    """

    model_config = ConfigDict(extra="forbid")

    mode: Mode = Field("off", description="off (plain tcp) or mtls")
    dir: str | None = Field(None, description="material directory (default "
                            "~/.config/flexhil/security/<profile>)")
    interface: str = Field("127.0.0.1", description="address the router listens on")
    port: int = Field(7447, ge=1, le=65535, description="router port")

    @field_validator("mode", mode="before")
    @classmethod
    def _mode(cls, v: Any) -> Any:
        # YAML (and --set security.mode=off) read a bare off as false.
        return "off" if v is False else v

    @field_validator("interface")
    @classmethod
    def _interface(cls, v: str) -> str:
        if v in ("0.0.0.0", "::", "[::]", "*", ""):
            raise ValueError("the router must listen on one configured interface, not all "
                             "of them")
        return v

    def material_dir(self, profile_name: str) -> Path:
        """The directory of this profile's material."""
        return Path(self.dir).expanduser() if self.dir else default_root() / profile_name

    @property
    def router_endpoint(self) -> str:
        """``tls/<interface>:<port>`` under mtls, ``tcp/<interface>:<port>`` otherwise."""
        host = f"[{self.interface}]" if ":" in self.interface else self.interface
        return f"{'tls' if self.mode == 'mtls' else 'tcp'}/{host}:{self.port}"


def secure_endpoint(endpoint: str) -> str:
    """``tcp/H:P`` as ``tls/H:P`` (other schemes unchanged): the mtls form of an endpoint."""
    return "tls/" + endpoint[4:] if endpoint.startswith("tcp/") else endpoint


def common_name(service: str, vehicle: str) -> str:
    """Certificate common name of a service of a vehicle: ``<service>.<vehicle>``."""
    return f"{service}.{keys.check_vehicle(vehicle)}"


# ---------------------------------------------------------------------------- identities


@dataclass(frozen=True)
class Identity:
    """Who a certificate stands for and what the router lets it do.

    Attributes are sets of key expressions (full Zenoh keys) per ACL message kind and flow.
    """

    name: str
    cn: str
    put: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    answer: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()
    watches_liveliness: bool = False
    #: Largest message it may receive (Zenoh's rx limit in its config), bytes.
    max_rx_bytes: int = 0


def _topic_keys(vehicle: str, names: Iterable[str]) -> list[str]:
    out: list[str] = []
    for n in names:
        if n == "**":
            out.append(f"{keys.PREFIX}/{vehicle}/**")
        elif n in ("event/*", "event/<kind>"):
            out.append(keys.all_events(vehicle))
        else:
            out.append(keys.key(vehicle, n))
    return sorted(set(out))


def identities(catalog: Any, vehicle: str) -> list[Identity]:
    """The identities of a catalog's services and tools, with their rights from the specs.

    Parameters
    ----------
    catalog
        A :class:`common.spec.Catalog` (services and tools).
    vehicle
        The vehicle whose keys the rights name.
    """
    out = []
    for spec in catalog.everyone():
        subs = list(spec.subscribes)
        if spec.sim_clock and "clock" not in subs and "**" not in subs:
            subs.append("clock")
        received = [*subs, *spec.queries]
        cap = max(topics.MAPS.max_bytes if n == "**" else topics.limits_of(n).max_bytes
                  for n in received) if received else topics.SMALL.max_bytes
        tokens = [keys.alive(vehicle, spec.name)] if spec.liveliness else []
        tokens += [keys.alive(vehicle, n) for n in spec.also_runs]
        out.append(Identity(
            name=spec.name, cn=common_name(spec.name, vehicle),
            put=tuple(_topic_keys(vehicle, spec.publishes)),
            subscribe=tuple(_topic_keys(vehicle, subs)),
            query=tuple(_topic_keys(vehicle, spec.queries)),
            answer=tuple(_topic_keys(vehicle, spec.answers)),
            tokens=tuple(sorted(tokens)),
            watches_liveliness=spec.watches_liveliness,
            max_rx_bytes=cap + RX_MARGIN_BYTES,
        ))
    return out


def access_control(idents: Sequence[Identity], vehicle: str) -> dict[str, Any]:
    """Zenoh ``access_control`` section (default deny) for these identities.

    Per identity: ingress ``put`` on what it publishes and egress ``put`` on what it subscribes
    (so a sample passes the router only from an allowed publisher to an allowed subscriber);
    ingress ``declare_subscriber`` on its subscriptions; ``query`` ingress / ``reply`` egress on
    what it queries, ``declare_queryable`` and ``reply`` ingress / ``query`` egress on what it
    answers; its liveliness tokens; and egress declarations under ``flexhil/<vehicle>/**`` (who
    subscribes what: routing metadata a publisher needs, no data).
    """
    everything = f"{keys.PREFIX}/{vehicle}/**"
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(rid: str, messages: list[str], flow: str, key_exprs: Sequence[str]) -> str | None:
        if not key_exprs:
            return None
        rules.append({"id": rid, "permission": "allow", "flows": [flow],
                      "messages": messages, "key_exprs": list(key_exprs)})
        return rid

    for ident in idents:
        n = ident.name
        alive_all = keys.all_alive(vehicle)
        ids = [
            rule(f"{n}:put", ["put", "delete"], "ingress", ident.put),
            rule(f"{n}:receive", ["put", "delete"], "egress", ident.subscribe),
            rule(f"{n}:subscribe", ["declare_subscriber"], "ingress", ident.subscribe),
            rule(f"{n}:query", ["query"], "ingress", ident.query),
            rule(f"{n}:replies", ["reply"], "egress", ident.query),
            rule(f"{n}:answer", ["declare_queryable", "reply"], "ingress", ident.answer),
            rule(f"{n}:queries", ["query"], "egress", ident.answer),
            rule(f"{n}:token", ["liveliness_token"], "ingress", ident.tokens),
            rule(f"{n}:routes", ["declare_subscriber", "declare_queryable"], "egress",
                 [everything]),
        ]
        if ident.watches_liveliness:
            ids += [
                rule(f"{n}:watch", ["declare_liveliness_subscriber", "liveliness_query"],
                     "ingress", [alive_all]),
                rule(f"{n}:tokens", ["liveliness_token", "reply"], "egress", [alive_all]),
            ]
        subjects.append({"id": n, "cert_common_names": [ident.cn]})
        policies.append({"id": n, "rules": [r for r in ids if r], "subjects": [n]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


# ---------------------------------------------------------------------------- certificates


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` with mode 0600 from the start (no window at 0644)."""
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)
    os.chmod(path, 0o600)


def _write_public(path: Path, data: bytes | str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    if isinstance(data, str):
        data = data.encode()
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _crypto() -> Any:
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError as exc:  # pragma: no cover - a dependency
        raise SecurityError("the 'cryptography' package is needed to create certificates, "
                            "on the ground station (pip install 'flexhil[ground]')") from exc
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _new_key() -> Any:
    _, _, _, ec, _, _ = _crypto()
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: Any) -> bytes:
    _, _, serialization, _, _, _ = _crypto()
    # PKCS#8: what rustls (Zenoh's TLS) reads.
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _load_key(path: Path) -> Any:
    _, _, serialization, _, _, _ = _crypto()
    try:
        return serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (OSError, ValueError) as exc:
        raise SecurityError(f"cannot read the private key {path}: {exc}") from None


def _load_cert(path: Path) -> Any:
    x509 = _crypto()[0]
    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except (OSError, ValueError) as exc:
        raise SecurityError(f"cannot read the certificate {path}: {exc}") from None


def make_ca(cn: str) -> tuple[Any, Any]:
    """A new self-signed CA: ``(key, certificate)``."""
    x509, hashes, _, _, _, NameOID = _crypto()
    key = _new_key()
    name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "flexhil"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])
    now = _dt.datetime.now(_dt.UTC)
    cert = (
        x509.CertificateBuilder().subject_name(name).issuer_name(name)
        .public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - _dt.timedelta(minutes=5))
        .not_valid_after(now + _dt.timedelta(days=VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                       critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def issue(ca_key: Any, ca_cert: Any, cn: str, hosts: Sequence[str] = (),
          server: bool = False) -> tuple[Any, Any]:
    """A key and a certificate for ``cn`` signed by the CA.

    Parameters
    ----------
    cn
        Common name: what the router's ``cert_common_names`` subjects match.
    hosts
        DNS names and IP addresses the certificate is valid for (servers; always includes
        ``cn`` as a DNS name).
    server
        Also usable as a TLS server certificate (the router; it connects to nothing).
    """
    x509, hashes, _, _, EKU, NameOID = _crypto()
    key = _new_key()
    now = _dt.datetime.now(_dt.UTC)
    sans: list[Any] = [x509.DNSName(cn)]
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    usages = [EKU.CLIENT_AUTH, *([EKU.SERVER_AUTH] if server else [])]
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "flexhil"),
                                 x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
        .issuer_name(ca_cert.subject).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _dt.timedelta(minutes=5))
        .not_valid_after(now + _dt.timedelta(days=VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.SubjectAlternativeName(list(dict.fromkeys(sans))), critical=False)
        .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                       critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def _cert_pem(cert: Any) -> bytes:
    _, _, serialization, _, _, _ = _crypto()
    return cert.public_bytes(serialization.Encoding.PEM)


# ---------------------------------------------------------------------------- material


@dataclass(frozen=True)
class Material:
    """Paths of one profile's security material (see the module docstring)."""

    root: Path

    @property
    def ca(self) -> Path:
        return self.root / "ca.pem"

    @property
    def ca_key(self) -> Path:
        return self.root / "ca.key"

    def cert(self, cn: str) -> Path:
        return self.root / "certs" / f"{cn}.pem"

    def key(self, cn: str) -> Path:
        return self.root / "keys" / f"{cn}.key"

    def client_config(self, service: str, vehicle: str) -> Path:
        return self.root / "zenoh" / f"{common_name(service, vehicle)}.json5"

    @property
    def router_config(self) -> Path:
        return self.root / "zenoh" / "router.json5"

    @property
    def manifest(self) -> Path:
        return self.root / "manifest.json"


def max_message_bytes() -> int:
    """Zenoh's rx ``max_message_size``: the largest per-topic cap plus a margin."""
    return max(t.limits.max_bytes for t in topics.TABLE) + RX_MARGIN_BYTES


def client_config(material: Material, cn: str, max_rx_bytes: int | None = None
                  ) -> dict[str, Any]:
    """A service's Zenoh config (mode and endpoints are added by :mod:`common.bus`).

    ``max_rx_bytes``: Zenoh's defragmentation limit, the largest message the service may
    receive (default :func:`max_message_bytes`).
    """
    return {
        "mode": "client",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {
            "rx": {"max_message_size": max_rx_bytes or max_message_bytes()},
            "tls": {
                "root_ca_certificate": str(material.ca),
                "connect_private_key": str(material.key(cn)),
                "connect_certificate": str(material.cert(cn)),
                # Zenoh sends the client certificate only with this set.
                "enable_mtls": True,
                # The router's certificate names its address (IP SAN): checked on connect.
                "verify_name_on_connect": True,
                "close_link_on_expiration": True,
            },
        }},
    }


def router_config(material: Material, endpoint: str, acl: dict[str, Any]) -> dict[str, Any]:
    """The router's Zenoh config: one mTLS listener, the access rules, the rx limit."""
    return {
        "mode": "router",
        "listen": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {
            # Only TLS: a plain tcp/ endpoint added by mistake cannot open.
            "protocols": ["tls"],
            "rx": {"max_message_size": max_message_bytes()},
            "tls": {
                "root_ca_certificate": str(material.ca),
                "listen_private_key": str(material.key(ROUTER_CN)),
                "listen_certificate": str(material.cert(ROUTER_CN)),
                "enable_mtls": True,
                "close_link_on_expiration": True,
            },
        }},
        "access_control": acl,
    }


def _dump(data: dict[str, Any], header: str) -> str:
    return f"// {header}\n// Generated by flexhil security init: edit the profile, not this.\n" + \
        json.dumps(data, indent=2) + "\n"


@dataclass
class InitResult:
    """What :func:`init_material` did."""

    root: Path
    created_ca: bool
    issued: list[str]
    configs: list[str]


def _fingerprint(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def init_material(
    profile: Any, catalog: Any | None = None, vehicle: str | None = None, force: bool = False,
    extra_hosts: Sequence[str] = (),
) -> InitResult:
    """Create (or complete) the CA, certificates and Zenoh configs of a profile.

    Existing keys and certificates are kept (unless ``force``: a new CA and new keys, i.e.
    rotation); configs and rules are rewritten when the specs or the profile changed.

    Parameters
    ----------
    profile
        A loaded :class:`common.config.Profile` (its ``security`` section, hosts, vehicle).
    catalog
        Services and tools (default: the profile's catalog).
    vehicle
        Vehicle whose identities to issue (default: the profile's).
    force
        Replace everything: new CA, new keys (every deployed key must be redeployed).
    extra_hosts
        More names/addresses the router certificate is valid for.

    Raises
    ------
    SecurityError
        Unreadable or inconsistent material, or no catalog.
    """
    cat = catalog if catalog is not None else profile.catalog
    if cat is None:
        raise SecurityError("security init needs the service catalog")
    sec: SecurityConfig = profile.security
    veh = keys.check_vehicle(vehicle or profile.vehicle)
    m = Material(sec.material_dir(profile.name))
    m.root.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(m.root, 0o700)
    created = False
    if force or not (m.ca.is_file() and m.ca_key.is_file()):
        ca_key, ca_cert = make_ca(f"flexhil CA ({profile.name})")
        _write_private(m.ca_key, _key_pem(ca_key))
        _write_public(m.ca, _cert_pem(ca_cert))
        created = True
    else:
        ca_key, ca_cert = _load_key(m.ca_key), _load_cert(m.ca)
    idents = identities(cat, veh)
    hosts = ["localhost", "127.0.0.1", sec.interface,
             *(h.address for h in profile.hosts.values()), *extra_hosts]
    issued: list[str] = []
    router_hosts = list(dict.fromkeys(hosts))
    wanted = [(ROUTER_CN, router_hosts, True), *((i.cn, [], False) for i in idents)]
    for cn, names, server in wanted:
        cert_p, key_p = m.cert(cn), m.key(cn)
        stale = created or force or not (cert_p.is_file() and key_p.is_file())
        if not stale and server:
            stale = not _covers(_load_cert(cert_p), names)
        if not stale:
            stale = _load_cert(cert_p).issuer != ca_cert.subject
        if stale:
            k, c = issue(ca_key, ca_cert, cn, names, server=server)
            _write_private(key_p, _key_pem(k))
            _write_public(cert_p, _cert_pem(c))
            issued.append(cn)
        else:
            os.chmod(key_p, 0o600)
    acl = access_control(idents, veh)
    endpoint = sec.router_endpoint if sec.mode == "mtls" else \
        f"tls/{sec.router_endpoint.split('/', 1)[1]}"
    configs = []
    _write_public(m.router_config, _dump(router_config(m, endpoint, acl),
                                         f"flexhil router of profile {profile.name}"))
    configs.append(str(m.router_config))
    for ident in idents:
        path = m.client_config(ident.name, veh)
        _write_public(path, _dump(client_config(m, ident.cn, ident.max_rx_bytes),
                                  f"flexhil {ident.cn}"))
        configs.append(str(path))
    _write_public(m.manifest, json.dumps({
        "format": FORMAT, "profile": profile.name, "vehicle": veh, "endpoint": endpoint,
        "inputs": _inputs_fingerprint(profile, cat, veh),
        "identities": [i.cn for i in idents],
    }, indent=2) + "\n")
    log.info("security material of %s in %s (issued: %s)", profile.name, m.root,
             ", ".join(issued) or "none")
    return InitResult(m.root, created, issued, configs)


def _covers(cert: Any, names: Sequence[str]) -> bool:
    x509 = _crypto()[0]
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return False
    have = {str(v) for v in san.get_values_for_type(x509.DNSName)}
    have |= {str(v) for v in san.get_values_for_type(x509.IPAddress)}
    return all(str(ipaddress.ip_address(n)) in have if _is_ip(n) else n in have for n in names)


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def _inputs_fingerprint(profile: Any, catalog: Any, vehicle: str) -> str:
    idents = identities(catalog, vehicle)
    return _fingerprint({
        "format": FORMAT, "security": profile.security.model_dump(mode="json"),
        "hosts": sorted(h.address for h in profile.hosts.values()),
        "identities": [i.__dict__ for i in idents],
        "limits": [(t.name, t.limits.max_bytes) for t in topics.TABLE],
    })


def ensure_material(profile: Any, catalog: Any | None = None,
                    vehicle: str | None = None, timeout_s: float = 60.0) -> Material:
    """The profile's material, created or brought up to date on first use (mtls only).

    Several processes may call this at once (``flexhil up`` starting services): an exclusive
    lock on ``<dir>/.lock`` (deadline ``timeout_s``) makes one of them write, the others read.
    """
    import fcntl
    import time

    cat = catalog if catalog is not None else profile.catalog
    veh = vehicle or profile.vehicle
    m = Material(profile.security.material_dir(profile.name))
    m.root.mkdir(parents=True, exist_ok=True, mode=0o700)
    with open(m.root / ".lock", "w") as lock:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise SecurityError(f"{m.root} stayed locked for {timeout_s:.0f} s (another "
                                        "flexhil writing it?)") from None
                time.sleep(0.05)
        try:
            current = None
            try:
                current = json.loads(m.manifest.read_text())
            except (OSError, ValueError):
                pass
            if current is None or current.get("inputs") != _inputs_fingerprint(
                    profile, cat, veh) or current.get("vehicle") != veh or not m.ca.is_file():
                init_material(profile, cat, vehicle=veh)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return m


def client_config_path(profile: Any, service: str, vehicle: str | None = None) -> Path:
    """The Zenoh config file of ``service`` under an mtls profile.

    Raises
    ------
    SecurityError
        The material is missing (``flexhil security init --profile P`` creates it).
    """
    veh = vehicle or profile.vehicle
    m = Material(profile.security.material_dir(profile.name))
    path = m.client_config(service, veh)
    if not path.is_file():
        raise SecurityError(
            f"no Zenoh certificate config for {common_name(service, veh)} in {m.root}: run "
            f"`flexhil security init --profile {profile.name}"
            + (f" --vehicle {veh}`" if veh != profile.vehicle else "`"))
    key = m.key(common_name(service, veh))
    if key.is_file() and stat.S_IMODE(key.stat().st_mode) & 0o077:
        raise SecurityError(f"{key} is readable by others (mode "
                            f"{stat.S_IMODE(key.stat().st_mode):o}): chmod 600 it")
    return path


def router_config_path(profile: Any) -> Path:
    """The router's Zenoh config file under an mtls profile (SecurityError when missing)."""
    m = Material(profile.security.material_dir(profile.name))
    if not m.router_config.is_file():
        raise SecurityError(f"no router config in {m.root}: run `flexhil security init "
                            f"--profile {profile.name}`")
    return m.router_config
