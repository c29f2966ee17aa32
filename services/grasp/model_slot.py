"""The grasp service's model slot: the GraspPointCNN it serves, verified hot swaps and rollback.

A release (`ModelRelease` + the ONNX bytes) is checked in this order before it can serve: the
Ed25519 signature over its envelope (manifest, weights hash, sequence) with the site's public
key, the sequence against the highest this gantry has seen (an old release offered again is
refused as ``replayed`` and counted), the manifest itself (schema, version), the sha256 of the
bytes against the envelope and the manifest, the ONNX graph's input/output against the manifest
(GraspCNN, loaded from a private temp folder) and the canary batch. Only then is it swapped in,
by replacing one reference: a plan that already took `current` finishes on the old model, no
plan waits for the swap. `offer` is blocking (onnxruntime loading): call it from a worker
thread. A rejected release changes nothing but the rejection record.

With a `state_dir` the served release (header + ONNX bytes) and the highest sequence are
persisted there (atomic files) on every change, and `restore` serves them again at start after
verifying them anew: a restarted gantry neither forgets its model nor accepts an older one.
"""

from __future__ import annotations

import functools
import json
import logging
import shutil
import tempfile
import threading
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Literal

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
from pydantic import BaseModel, ValidationError

from services.grasp.cnn import GraspCNN
from shared.errors import BadInput, Conflict, LeafGraspError, ModelError
from shared.files import write_bytes_atomic, write_json_atomic
from shared.messages import ModelRelease
from shared.model_manifest import MANIFEST_FILENAME, MODEL_FILENAME, ModelManifest, sha256_bytes, utc_now
from shared.signing import key_id, load_public_key, verify_release
from shared.wire import decode

__all__ = [
    "MAX_MODEL_BYTES",
    "LoadedModel",
    "ModelInfo",
    "ModelSlot",
    "Rejection",
    "ReleaseRejected",
    "RejectReason",
]

log = logging.getLogger(__name__)

_RELEASE_FILE, _HIGHEST_FILE = "release.json", "highest_sequence.json"
# GraspPointCNN is ~0.5 MB; anything near this is not one of ours.
MAX_MODEL_BYTES = 64 * 1024 * 1024

RejectReason = Literal[
    "malformed",
    "no_public_key",
    "unknown_key",
    "bad_signature",
    "replayed",
    "bad_manifest",
    "version_mismatch",
    "too_large",
    "sha256_mismatch",
    "bad_model",
    "canary_failed",
]


class ReleaseRejected(ModelError):
    """A release failed verification; `reason` is the short machine reason (RejectReason)."""

    code = "release_rejected"

    def __init__(self, reason: RejectReason, message: str, *, version: str | None = None) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason: RejectReason = reason
        self.version = version


@dataclass(frozen=True, slots=True)
class LoadedModel:
    """One model that passed every check, as the slot serves it."""

    cnn: GraspCNN
    source: Literal["directory", "release"]
    loaded_at: datetime
    key_id: str | None = None
    released_at: datetime | None = None
    release: ModelRelease | None = None  # kept with its bytes: what the state folder persists
    model_bytes: bytes | None = None

    @property
    def sequence(self) -> int | None:
        return self.release.sequence if self.release is not None else None

    @property
    def version(self) -> str:
        return self.cnn.version


@dataclass(frozen=True, slots=True)
class Rejection:
    version: str | None
    reason: RejectReason
    message: str
    at: datetime


class ModelInfo(BaseModel):
    """`GET /v1/model`: what is served, what it replaced, and the last release refused."""

    version: str | None
    source: Literal["directory", "release"] | None = None
    since: datetime | None = None
    created_at: datetime | None = None
    parent: str | None = None
    val_accuracy: float | None = None
    key_id: str | None = None
    sequence: int | None = None
    highest_sequence: int = 0
    previous_version: str | None = None
    trusted_key_id: str | None = None
    accepted_total: int = 0
    rejected_total: int = 0
    replays_rejected: int = 0
    last_rejected: str | None = None
    last_rejection_reason: str | None = None
    last_rejected_at: datetime | None = None


class ModelSlot:
    """The current and previous GraspCNN; thread-safe. Read `current` once per plan and keep it."""

    def __init__(
        self,
        *,
        public_key_path: Path | None,
        num_threads: int = 1,
        workdir: Path | None = None,
        max_model_bytes: int = MAX_MODEL_BYTES,
        state_dir: Path | None = None,
    ) -> None:
        self._public_key_path = Path(public_key_path) if public_key_path is not None else None
        self._public_key: Ed25519PublicKey | None = None
        self._public_key_id: str | None = None
        if self._public_key_path is not None:
            try:
                self._trusted_key()
            except ModelError as exc:
                # Not fatal: the site key may be provisioned after the gantry starts; until it
                # loads, every release is refused with this reason.
                log.error("site public key not loaded yet: %s", exc.message)
        self._num_threads = num_threads
        self._workdir = Path(workdir) if workdir is not None else None
        self._max_model_bytes = max_model_bytes
        self._current: LoadedModel | None = None
        self._previous: LoadedModel | None = None
        self._since: datetime | None = None
        self._swap_lock = threading.Lock()  # guards (_current, _previous, _since) as a pair
        self._offer_lock = threading.Lock()  # one verification at a time
        self._last_rejection: Rejection | None = None
        self._state_dir = Path(state_dir) if state_dir is not None else None
        self.highest_sequence = 0
        self.accepted_total = 0
        self.rejected_total = 0
        self.replays_rejected = 0

    # ---------------------------------------------------------------------------------------
    # What is served

    @property
    def current(self) -> LoadedModel | None:
        # One attribute read: atomic, so a caller gets either the old or the new model, whole.
        return self._current

    @property
    def cnn(self) -> GraspCNN | None:
        cur = self._current
        return cur.cnn if cur is not None else None

    @property
    def version(self) -> str | None:
        cur = self._current
        return cur.version if cur is not None else None

    @property
    def previous_version(self) -> str | None:
        prev = self._previous
        return prev.version if prev is not None else None

    @property
    def since(self) -> datetime | None:
        return self._since

    @property
    def last_rejection(self) -> Rejection | None:
        return self._last_rejection

    @property
    def trusted_key_id(self) -> str | None:
        return self._public_key_id

    def info(self) -> ModelInfo:
        with self._swap_lock:
            cur, prev, since = self._current, self._previous, self._since
        rej = self._last_rejection
        manifest = cur.cnn.manifest if cur is not None else None
        return ModelInfo(
            version=cur.version if cur else None,
            source=cur.source if cur else None,
            since=since,
            created_at=manifest.created_at if manifest else None,
            parent=manifest.parent if manifest else None,
            val_accuracy=manifest.metrics.val_accuracy if manifest else None,
            key_id=cur.key_id if cur else None,
            sequence=cur.sequence if cur else None,
            highest_sequence=self.highest_sequence,
            previous_version=prev.version if prev else None,
            trusted_key_id=self._public_key_id,
            accepted_total=self.accepted_total,
            rejected_total=self.rejected_total,
            replays_rejected=self.replays_rejected,
            last_rejected=rej.version if rej else None,
            last_rejection_reason=f"{rej.reason}: {rej.message}" if rej else None,
            last_rejected_at=rej.at if rej else None,
        )

    # ---------------------------------------------------------------------------------------
    # Changing it

    def load_directory(self, model_dir: Path) -> LoadedModel:
        """Serve the model in `model_dir` (start-up); ModelError if it fails GraspCNN's checks or
        the canary. No signature: the folder is part of this installation, not a release."""
        cnn = GraspCNN(Path(model_dir), num_threads=self._num_threads)
        cnn.canary()
        loaded = LoadedModel(cnn, "directory", utc_now())
        self._swap_in(loaded)
        return loaded

    def offer_payload(self, payload: bytes) -> LoadedModel:
        """`offer` for a wire message (ModelRelease header + array ``model``)."""
        try:
            release, arrays = decode(payload, ModelRelease)
        except BadInput as exc:
            raise self._reject(None, "malformed", exc.message) from exc
        model = arrays.get("model")
        if model is None or model.dtype.itemsize != 1 or model.ndim != 1:
            raise self._reject(release.version, "malformed", "release has no 1-D byte array 'model'")
        return self.offer(release, model.tobytes())

    def offer(self, release: ModelRelease, model_bytes: bytes) -> LoadedModel:
        """Verify `release` and swap it in; returns what is served afterwards.

        Idempotent: offering the release already served (same sequence, same bytes) is a no-op
        (late joiners get the same release twice: once published, once from ``…/latest``).
        ReleaseRejected otherwise, ``replayed`` for a sequence at or below the highest seen.
        """
        with self._offer_lock:
            cur = self._current
            if (cur is not None and cur.sequence == release.sequence and cur.version == release.version
                    and cur.cnn.manifest.sha256 == sha256_bytes(model_bytes)):
                log.info("release %s (sequence %d) is already served", release.version, release.sequence)
                return cur
            manifest = self._verify(release, model_bytes)
            if release.sequence <= self.highest_sequence:
                self.replays_rejected += 1
                raise self._reject(
                    release.version, "replayed",
                    f"sequence {release.sequence} is not above {self.highest_sequence}, the highest this gantry "
                    "has seen (an old release offered again; a rollback comes as a new release)",
                )
            cnn = self._load(release.version, manifest, release.manifest_json, model_bytes)
            loaded = LoadedModel(cnn, "release", utc_now(), release.key_id, release.released_at, release, model_bytes)
            self.highest_sequence = release.sequence
            self._persist(loaded)
            old = self._swap_in(loaded)
            self.accepted_total += 1
            log.info("serving GraspPointCNN %s, sequence %d (was %s)", loaded.version, release.sequence,
                     old.version if old else None)
            return loaded

    def rollback(self) -> LoadedModel:
        """Serve the previous model again (the replaced one becomes the previous); Conflict if none."""
        with self._offer_lock:
            with self._swap_lock:
                if self._previous is None:
                    raise Conflict("there is no previous model to roll back to")
                self._current, self._previous = self._previous, self._current
                self._since = utc_now()
                cur = self._current
            self._persist(cur)
        log.warning("rolled back to GraspPointCNN %s", cur.version)
        return cur

    def restore(self) -> LoadedModel | None:
        """At start: the highest sequence seen and the release served before, verified again and
        swapped in (None when there is none or it no longer verifies: then the folder model serves)."""
        if self._state_dir is None:
            return None
        highest = self._state_dir / _HIGHEST_FILE
        if highest.exists():
            try:
                self.highest_sequence = int(json.loads(highest.read_text())["sequence"])
            except (ValueError, KeyError, TypeError) as exc:
                raise ModelError(f"{highest} is unreadable ({exc}): refusing to forget which releases are old") from exc
        header, model = self._state_dir / _RELEASE_FILE, self._state_dir / MODEL_FILENAME
        if not (header.exists() and model.exists()):
            return None
        try:
            release = ModelRelease.model_validate_json(header.read_text())
            model_bytes = model.read_bytes()
            self.highest_sequence = max(self.highest_sequence, release.sequence)
            manifest = self._verify(release, model_bytes, count=False)
            cnn = self._load(release.version, manifest, release.manifest_json, model_bytes, count=False)
        except (ReleaseRejected, ValidationError, OSError) as exc:
            log.error("the persisted release in %s does not verify any more (%s); serving the folder model",
                      self._state_dir, exc)
            return None
        loaded = LoadedModel(cnn, "release", utc_now(), release.key_id, release.released_at, release, model_bytes)
        self._swap_in(loaded)
        log.info("restored GraspPointCNN %s, sequence %d (highest seen %d)", loaded.version, release.sequence,
                 self.highest_sequence)
        return loaded

    def _persist(self, loaded: LoadedModel) -> None:
        """The served release and the highest sequence, on disk before anything depends on them."""
        if self._state_dir is None:
            return
        header, model = self._state_dir / _RELEASE_FILE, self._state_dir / MODEL_FILENAME
        if loaded.release is not None and loaded.model_bytes is not None:
            # Bytes first: a header on disk always has its weights beside it.
            write_bytes_atomic(model, loaded.model_bytes)
            write_bytes_atomic(header, loaded.release.model_dump_json().encode("utf-8"), sync_dir=True)
        else:  # the installation's folder model: nothing to restore but the highest sequence
            header.unlink(missing_ok=True)
            model.unlink(missing_ok=True)
        write_json_atomic(self._state_dir / _HIGHEST_FILE, {"sequence": self.highest_sequence}, sync_dir=True)

    # ---------------------------------------------------------------------------------------

    def _swap_in(self, loaded: LoadedModel) -> LoadedModel | None:
        with self._swap_lock:
            old = self._current
            self._previous = old if old is not None else self._previous
            self._current = loaded
            self._since = loaded.loaded_at
        return old

    def _reject(self, version: str | None, reason: RejectReason, message: str, *, count: bool = True) -> ReleaseRejected:
        if not count:  # re-verifying what this gantry persisted: not an offer
            return ReleaseRejected(reason, message, version=version)
        self.rejected_total += 1
        self._last_rejection = Rejection(version, reason, message, utc_now())
        log.warning("model release %s rejected (%s): %s", version, reason, message)
        return ReleaseRejected(reason, message, version=version)

    def _trusted_key(self) -> Ed25519PublicKey | None:
        if self._public_key is None and self._public_key_path is not None:
            key = load_public_key(self._public_key_path)
            self._public_key, self._public_key_id = key, key_id(key)
            log.info("trusting release signing key %s (%s)", self._public_key_id, self._public_key_path)
        return self._public_key

    def _verify(self, release: ModelRelease, model_bytes: bytes, *, count: bool = True) -> ModelManifest:
        version = release.version
        reject = functools.partial(self._reject, count=count)
        try:
            trusted = self._trusted_key()
        except ModelError as exc:
            raise reject(version, "no_public_key", exc.message) from exc
        if trusted is None:
            raise reject(version, "no_public_key", "this gantry has no site public key configured")
        if release.key_id != self._public_key_id:
            raise reject(
                version,
                "unknown_key",
                f"signed with key {release.key_id!r}; this gantry trusts {self._public_key_id!r}",
            )
        try:
            verify_release(trusted, release)
        except ModelError as exc:
            raise reject(version, "bad_signature", exc.message) from exc
        try:
            manifest = ModelManifest.model_validate_json(release.manifest_json)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"]) or "manifest"
            raise reject(version, "bad_manifest", f"{where}: {first['msg']}") from exc
        if manifest.version != version:
            raise reject(
                version, "version_mismatch", f"release says {version!r}, manifest says {manifest.version!r}"
            )
        if len(model_bytes) > self._max_model_bytes:
            raise reject(version, "too_large", f"model is {len(model_bytes)} bytes")
        digest = sha256_bytes(model_bytes)
        if digest != manifest.sha256 or digest != release.weights_sha256:
            raise reject(
                version, "sha256_mismatch", f"bytes hash to {digest[:16]}…, manifest says {manifest.sha256[:16]}…"
            )
        return manifest

    def _load(
        self, version: str, manifest: ModelManifest, manifest_json: str, model_bytes: bytes, *, count: bool = True
    ) -> GraspCNN:
        reject = functools.partial(self._reject, count=count)
        if self._workdir is not None:
            self._workdir.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f"release-{manifest.version}-", dir=self._workdir))
        try:
            (tmp / MODEL_FILENAME).write_bytes(model_bytes)
            (tmp / MANIFEST_FILENAME).write_text(manifest_json, encoding="utf-8")
            try:
                cnn = GraspCNN(tmp, num_threads=self._num_threads)
            except LeafGraspError as exc:
                raise reject(version, "bad_model", exc.message) from exc
            try:
                cnn.canary()
            except LeafGraspError as exc:
                raise reject(version, "canary_failed", exc.message) from exc
            return cnn
        finally:
            # The session holds the verified bytes in memory; the files are not needed any more.
            shutil.rmtree(tmp, ignore_errors=True)
