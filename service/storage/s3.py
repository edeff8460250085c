"""The S3 storage backend (boto3), for AWS S3 and S3-compatible stores.

What S3-compatible stores need, all from settings:
- an endpoint URL and path-style addressing (`http://host:port/bucket/key`): local
  and self-hosted endpoints have no per-bucket DNS names;
- checksums only when an operation requires them: boto3 1.36+ adds CRC checksums to
  every upload by default, which many S3-compatible stores reject;
- downloads are presigned URLs signed for the public endpoint. The host is part of the
  SigV4 signature, so a URL signed for the internal name (`http://s3:8333`) cannot
  be rewritten for clients: a second client, configured with the public endpoint,
  signs them (presigning is computed locally; it sends no request).
Files from `s3_multipart_bytes` on upload in parts of that size (S3's minimum part is
5 MiB); boto3's transfer manager aborts the upload when a part fails.
Credentials come from boto3's usual chain (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY,
a profile, an instance role).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import IO, Any

import boto3
from boto3.s3.transfer import TransferConfig
from botocore.config import Config
from botocore.exceptions import BotoCoreError, ClientError

from service.settings import Settings
from service.storage.base import CHUNK, NotFound, ObjectInfo, Storage, StorageError, check_key

_MISSING = {"404", "NoSuchKey", "NotFound"}
#: Most keys one DeleteObjects request may name.
_DELETE_BATCH = 1000


@contextmanager
def _errors(what: str) -> Iterator[None]:
    """botocore's errors as StorageError (NotFound for a missing key), which the API
    turns into 404 / 503."""
    try:
        yield
    except ClientError as exc:
        code = str(exc.response.get("Error", {}).get("Code", ""))
        if code in _MISSING:
            raise NotFound(what) from None
        raise StorageError(f"S3 refused {what}: {code} {exc.response.get('Error', {}).get('Message', '')}") from None
    except BotoCoreError as exc:
        raise StorageError(f"S3 is not reachable for {what}: {exc}") from None


class S3Storage(Storage):
    def __init__(
        self,
        bucket: str,
        client: Any,  # boto3 S3 clients (untyped)
        presigner: Any,
        presign_seconds: int,
        transfer: TransferConfig,
        create_bucket: bool = False,
    ):
        self.bucket = bucket
        self.client = client
        self.presigner = presigner
        self.presign_seconds = presign_seconds
        self.transfer = transfer
        self.create_bucket = create_bucket

    @classmethod
    def from_settings(cls, settings: Settings) -> S3Storage:
        if not settings.s3_bucket:  # Settings refuses storage "s3" without one
            raise StorageError("S3 storage needs a bucket (PANO3D_S3_BUCKET)")
        config = Config(
            signature_version="s3v4",
            s3={"addressing_style": settings.s3_addressing_style},
            request_checksum_calculation=settings.s3_checksums,
            response_checksum_validation=settings.s3_checksums,
            retries={"max_attempts": 3, "mode": "standard"},
        )
        session = boto3.session.Session()  # sessions are not thread-safe; the clients made from one are

        def client(endpoint: str | None) -> Any:
            return session.client("s3", endpoint_url=endpoint, region_name=settings.s3_region, config=config)

        transfer = TransferConfig(
            multipart_threshold=settings.s3_multipart_bytes, multipart_chunksize=settings.s3_multipart_bytes
        )
        return cls(
            settings.s3_bucket,
            client(settings.s3_endpoint_url),
            client(settings.s3_public_endpoint_url or settings.s3_endpoint_url),
            settings.s3_presign_seconds,
            transfer,
            settings.s3_create_bucket,
        )

    def put(self, key: str, data: bytes | IO[bytes]) -> ObjectInfo:
        check_key(key)
        with _errors(key):
            if isinstance(data, (bytes, bytearray, memoryview)):
                self.client.put_object(Bucket=self.bucket, Key=key, Body=bytes(data))
            else:
                self.client.upload_fileobj(data, self.bucket, key, Config=self.transfer)
        return self.stat(key)

    def stat(self, key: str) -> ObjectInfo:
        with _errors(key):
            head = self.client.head_object(Bucket=self.bucket, Key=check_key(key))
        return ObjectInfo(key, int(head["ContentLength"]), head["ETag"], head["LastModified"].timestamp())

    def stream(self, key: str, start: int = 0, end: int | None = None) -> Iterator[bytes]:
        args = {"Bucket": self.bucket, "Key": check_key(key)}
        if start or end is not None:
            args["Range"] = f"bytes={start}-{'' if end is None else end}"
        with _errors(key):
            body = self.client.get_object(**args)["Body"]
        return self._chunks(key, body)

    @staticmethod
    def _chunks(key: str, body: Any) -> Iterator[bytes]:  # botocore's StreamingBody
        with _errors(key), body:
            yield from body.iter_chunks(CHUNK)

    def list(self, prefix: str) -> list[ObjectInfo]:
        items = []
        with _errors(f"listing {prefix}"):
            for page in self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=prefix):
                items += [
                    ObjectInfo(o["Key"], int(o["Size"]), o["ETag"], o["LastModified"].timestamp())
                    for o in page.get("Contents", [])
                ]
        return sorted(items, key=lambda i: i.key)

    def delete(self, key: str) -> None:
        with _errors(key):
            self.client.delete_object(Bucket=self.bucket, Key=check_key(key))

    def delete_prefix(self, prefix: str) -> int:
        keys = [i.key for i in self.list(prefix)]
        for k in range(0, len(keys), _DELETE_BATCH):
            batch = [{"Key": key} for key in keys[k : k + _DELETE_BATCH]]
            with _errors(f"deleting {prefix}"):
                self.client.delete_objects(Bucket=self.bucket, Delete={"Objects": batch, "Quiet": True})
        return len(keys)

    def url(self, key: str, filename: str, content_type: str) -> str | None:
        signed: str = self.presigner.generate_presigned_url(
            "get_object",
            ExpiresIn=self.presign_seconds,
            Params={
                "Bucket": self.bucket,
                "Key": check_key(key),
                "ResponseContentType": content_type,
                "ResponseContentDisposition": f'attachment; filename="{filename}"',
            },
        )
        return signed

    def check(self) -> None:
        """Readiness: the bucket answers; created here first when PANO3D_S3_CREATE_BUCKET is on."""
        try:
            with _errors(f"bucket {self.bucket}"):
                self.client.head_bucket(Bucket=self.bucket)
        except NotFound:
            if not self.create_bucket:
                raise StorageError(
                    f"S3 bucket {self.bucket!r} does not exist; create it, or set PANO3D_S3_CREATE_BUCKET=true"
                ) from None
            with _errors(f"creating bucket {self.bucket}"):
                self.client.create_bucket(Bucket=self.bucket)
