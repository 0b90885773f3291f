"""Standard Webhooks signatures against the spec's published example, rotation (two signatures), the receiver's
checks; the SSRF guard; viewer tokens."""
import base64
import time

import pytest

from api import viewer_tokens
from services.webhooks import signing
from services.webhooks.config import WebhookSettings
from services.webhooks.delivery import UnsafeDestination, check_destination

# The example of the Standard Webhooks specification (standard-webhooks/spec, "Verifying webhook authenticity")
SECRET = "whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw"
MSG_ID = "msg_p5jXN8AQM9LWM0D4loKWxJek"
TIMESTAMP = 1614265330
BODY = '{"test": 2432232314}'
SIGNATURE = "v1,g0hM9SsE+OTPJTGt/tmIKtSyZlE3uFJELVlNIOLJ1OE="


def test_the_spec_example_vector():
    assert signing.sign(SECRET, MSG_ID, TIMESTAMP, BODY) == SIGNATURE
    headers = {"webhook-id": MSG_ID, "webhook-timestamp": str(TIMESTAMP), "webhook-signature": SIGNATURE}
    signing.verify(BODY, headers, SECRET, now=TIMESTAMP + 10)
    signing.verify(BODY.encode(), {k.title(): v for k, v in headers.items()}, SECRET, now=TIMESTAMP)


@pytest.mark.parametrize("change", ["body", "id", "secret", "stale", "future", "version", "missing"])
def test_verify_rejects(change):
    body, headers, secret, now = BODY, {"webhook-id": MSG_ID, "webhook-timestamp": str(TIMESTAMP),
                                        "webhook-signature": SIGNATURE}, SECRET, TIMESTAMP
    if change == "body":
        body = BODY.replace("2", "3")
    elif change == "id":
        headers["webhook-id"] = "msg_other"
    elif change == "secret":
        secret = signing.generate_secret()
    elif change == "stale":
        now = TIMESTAMP + 301
    elif change == "future":
        now = TIMESTAMP - 301
    elif change == "version":
        headers["webhook-signature"] = SIGNATURE.replace("v1,", "v1a,")
    else:
        del headers["webhook-signature"]
    with pytest.raises(signing.WebhookVerificationError):
        signing.verify(body, headers, secret, now=now)


def test_rotation_sends_both_signatures_and_either_secret_verifies():
    old, new = signing.generate_secret(), signing.generate_secret()
    now = int(time.time())
    headers = signing.headers([new, old], "msg_1", now, b"{}")
    assert len(headers["webhook-signature"].split()) == 2
    signing.verify(b"{}", headers, old)
    signing.verify(b"{}", headers, new)
    signing.verify(b"{}", headers, [signing.generate_secret(), new])


def test_generated_secrets_have_the_spec_format():
    s = signing.generate_secret()
    assert s.startswith("whsec_") and 24 <= len(base64.b64decode(s[6:])) <= 64


@pytest.mark.parametrize("url", ["http://127.0.0.1/x", "http://localhost:8080/", "http://10.1.2.3/",
                                 "http://192.168.0.1/", "http://169.254.169.254/latest/meta-data/",
                                 "http://[::1]/", "http://0.0.0.0/", "ftp://example.com/", "http:///nohost"])
def test_private_and_odd_destinations_are_refused(url):
    with pytest.raises(UnsafeDestination):
        check_destination(url, WebhookSettings(allow_hosts=()))


def test_the_allow_list_admits_loopback():
    check_destination("http://127.0.0.1:9/hook", WebhookSettings(allow_hosts=("127.0.0.1",)))
    check_destination("http://127.0.0.1:9/hook", WebhookSettings(allow_hosts=("127.0.0.0/8",)))
    with pytest.raises(UnsafeDestination):
        check_destination("http://10.0.0.1/", WebhookSettings(allow_hosts=("127.0.0.1",)))


def test_backoff_follows_the_spec_schedule_scaled():
    s = WebhookSettings(backoff_scale=1.0)
    assert [s.delay_before(n) for n in range(1, 11)] == [0, 5, 300, 1800, 7200, 18000, 36000, 50400, 72000, 86400]
    assert WebhookSettings(backoff_scale=0.01).delay_before(3) == pytest.approx(3.0)


def test_viewer_tokens_expire_and_bind_job_and_tenant():
    key = b"k" * 32
    t = viewer_tokens.make_token(key, "tenant", "job", ttl_s=600, now=1000)
    assert viewer_tokens.check_token(key, "tenant", "job", t, now=1500)
    assert not viewer_tokens.check_token(key, "tenant", "job", t, now=1000 + 2000)
    assert not viewer_tokens.check_token(key, "other", "job", t, now=1500)
    assert not viewer_tokens.check_token(key, "tenant", "job2", t, now=1500)
    assert not viewer_tokens.check_token(b"x" * 32, "tenant", "job", t, now=1500)
    assert not viewer_tokens.check_token(key, "tenant", "job", "garbage", now=1500)
