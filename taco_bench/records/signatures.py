"""Who vouches for a re-evaluation: SSH signatures over stamps, as git signs commits.

A verifier signs each stamp with their SSH key (``ssh-keygen -Y sign``, OpenSSH's
standard tool, in the namespace :data:`NAMESPACE`); the repository lists whose keys
it trusts in an allowed-signers file (OpenSSH's format, the one git's
``gpg.ssh.allowedSignersFile`` reads: ``principal [namespaces="..."] key-type base64``).
A stamp counts only where its signature verifies against the key listed for its signer.

Signing needs ssh-keygen and the verifier's key; checking needs neither: the signature
(OpenSSH's SSHSIG format, PROTOCOL.sshsig) is verified here, with the ``cryptography``
package, so that every build of the page, on any machine, checks the same stamps the
same way. Ed25519 keys only (``ssh-keygen -t ed25519``): one kind, the one OpenSSH
recommends, keeps the checking code small.
"""

from __future__ import annotations

import base64
import hashlib
import shutil
import struct
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

NAMESPACE = "taco-bench-stamp"  # a signature made for anything else is not a stamp's
KEY_TYPE = "ssh-ed25519"
_MAGIC = b"SSHSIG"
_ARMOR = ("-----BEGIN SSH SIGNATURE-----", "-----END SSH SIGNATURE-----")
_HASHES = {"sha256": hashlib.sha256, "sha512": hashlib.sha512}


class SignatureError(ValueError):
    """A signature that does not verify, or a signer or key that is not allowed."""


class SigningError(RuntimeError):
    """A stamp could not be signed (no ssh-keygen, a key it cannot use)."""


@dataclass(frozen=True)
class AllowedSigner:
    principal: str
    key: bytes  # the public key blob (string key-type, string 32 key bytes)


def _strings(blob: bytes) -> list[bytes]:
    """SSH wire strings (uint32 length, bytes), one after another, to the blob's end."""
    out, at = [], 0
    while at < len(blob):
        if at + 4 > len(blob):
            raise SignatureError("truncated")
        (size,) = struct.unpack(">I", blob[at:at + 4])
        if at + 4 + size > len(blob):
            raise SignatureError("truncated")
        out.append(blob[at + 4:at + 4 + size])
        at += 4 + size
    return out


def _string(data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + data


def read_allowed_signers(path: Path) -> list[AllowedSigner]:
    """The allowed-signers file's Ed25519 keys whose namespaces (if stated) include
    :data:`NAMESPACE`; a missing file lists nobody. Comments and other key types are
    passed over; a line that names an Ed25519 key that does not decode is an error."""
    path = Path(path)
    if not path.exists():
        return []
    signers = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        try:
            at = fields.index(KEY_TYPE)
        except ValueError:
            continue
        options = " ".join(fields[1:at])
        if "namespaces=" in options and NAMESPACE not in options:
            continue
        try:
            key = base64.b64decode(fields[at + 1], validate=True)
            kind, raw = _strings(key)
        except (IndexError, ValueError) as err:
            raise SignatureError(f"{path}:{number}: the {KEY_TYPE} key does not decode "
                                 f"({err}): paste the line of the signer's .pub file") from None
        if kind != KEY_TYPE.encode() or len(raw) != 32:
            raise SignatureError(f"{path}:{number}: not an Ed25519 public key")
        signers.append(AllowedSigner(fields[0], key))
    return signers


def _unarmor(armored: str) -> bytes:
    text = armored.strip()
    if not (text.startswith(_ARMOR[0]) and text.endswith(_ARMOR[1])):
        raise SignatureError("not an SSH signature (no BEGIN/END SSH SIGNATURE lines)")
    body = "".join(text[len(_ARMOR[0]):-len(_ARMOR[1])].split())
    try:
        return base64.b64decode(body, validate=True)
    except ValueError:
        raise SignatureError("its base64 does not decode") from None


def check_signature(message: bytes, armored: str, signer: str,
                    allowed: list[AllowedSigner]) -> None:
    """Nothing if ``armored`` is ``signer``'s SSH signature of ``message`` in
    :data:`NAMESPACE`, made with a key the allowed signers list for ``signer``; else a
    SignatureError saying which of those fails."""
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    blob = _unarmor(armored)
    if not blob.startswith(_MAGIC) or blob[6:10] != struct.pack(">I", 1):
        raise SignatureError("not an SSHSIG signature of version 1")
    fields = _strings(blob[10:])
    if len(fields) != 5:
        raise SignatureError("its fields do not parse")
    key, namespace, reserved, hash_name, signature = fields
    if namespace != NAMESPACE.encode():
        raise SignatureError(f"made for namespace '{namespace.decode(errors='replace')}', "
                             f"not '{NAMESPACE}'")
    keys = {entry.key for entry in allowed if entry.principal == signer}
    if not keys:
        raise SignatureError(f"signer '{signer}' is not in the allowed signers")
    if key not in keys:
        raise SignatureError(f"made with a key the allowed signers do not list for '{signer}'")
    hasher = _HASHES.get(hash_name.decode(errors="replace"))
    if hasher is None:
        raise SignatureError(f"hash '{hash_name.decode(errors='replace')}' is not sha256/512")
    kind, raw = _strings(signature)
    if kind != KEY_TYPE.encode() or len(raw) != 64:
        raise SignatureError("not an Ed25519 signature")
    signed = (_MAGIC + _string(namespace) + _string(reserved) + _string(hash_name)
              + _string(hasher(message).digest()))
    try:
        Ed25519PublicKey.from_public_bytes(_strings(key)[1]).verify(raw, signed)
    except InvalidSignature:
        raise SignatureError("does not verify: the stamp was changed after it was "
                             "signed, or signed by another key") from None


def armored_signature(message: bytes, private_key) -> str:
    """The SSHSIG signature of ``message`` in :data:`NAMESPACE` by an Ed25519
    ``private_key`` (cryptography's), as ``ssh-keygen -Y sign`` writes it."""
    from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

    public = private_key.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw)
    key = _string(KEY_TYPE.encode()) + _string(public)
    namespace, hash_name = NAMESPACE.encode(), b"sha512"
    signed = (_MAGIC + _string(namespace) + _string(b"") + _string(hash_name)
              + _string(hashlib.sha512(message).digest()))
    signature = _string(KEY_TYPE.encode()) + _string(private_key.sign(signed))
    blob = (_MAGIC + struct.pack(">I", 1) + _string(key) + _string(namespace) + _string(b"")
            + _string(hash_name) + _string(signature))
    text = base64.b64encode(blob).decode()
    lines = [text[i:i + 70] for i in range(0, len(text), 70)]
    return "\n".join([_ARMOR[0], *lines, _ARMOR[1]]) + "\n"


def public_key_line(private_key, principal: str) -> str:
    """The allowed-signers line of ``private_key``'s public half for ``principal``."""
    from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

    public = private_key.public_key().public_bytes(Encoding.OpenSSH, PublicFormat.OpenSSH)
    return f'{principal} namespaces="{NAMESPACE}" {public.decode()}'


def sign(message: bytes, key: Path) -> str:
    """``message`` signed with the private key file ``key`` in :data:`NAMESPACE`: the
    armored signature text. By ``ssh-keygen -Y sign`` where OpenSSH is installed (it
    asks for a passphrase, or uses ssh-agent); else here, for an unencrypted Ed25519
    key in OpenSSH's format (the same signature: ``ssh-keygen -Y verify`` accepts it)."""
    tool = shutil.which("ssh-keygen")
    if tool is None:
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
        from cryptography.hazmat.primitives.serialization import load_ssh_private_key

        try:
            private = load_ssh_private_key(Path(key).read_bytes(), password=None)
        except (OSError, ValueError, TypeError) as err:
            raise SigningError(f"{key}: cannot be read as an unencrypted OpenSSH key "
                               f"({err}); install openssh-client to sign with ssh-keygen"
                               ) from None
        if not isinstance(private, Ed25519PrivateKey):
            raise SigningError(f"{key}: not an Ed25519 key (ssh-keygen -t ed25519 makes one)")
        return armored_signature(message, private)
    with tempfile.TemporaryDirectory(prefix="taco-bench-sign-") as folder:
        data = Path(folder) / "stamp"
        data.write_bytes(message)
        done = subprocess.run([tool, "-Y", "sign", "-f", str(key), "-n", NAMESPACE, str(data)],
                              capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
        signature = data.with_name("stamp.sig")
        if done.returncode != 0 or not signature.exists():
            raise SigningError(f"ssh-keygen -Y sign -f {key} failed: "
                               f"{done.stderr.strip() or done.returncode}")
        return signature.read_text()
