"""Per-tenant request-rate limit: a token bucket, in Redis when configured (shared by all API processes),
else in this process."""
from __future__ import annotations

import threading
import time

# KEYS[1] bucket; ARGV rate, burst, now. Returns {allowed, seconds_until_a_token}.
_LUA = """
local b = redis.call('HMGET', KEYS[1], 't', 'ts')
local rate, burst, now = tonumber(ARGV[1]), tonumber(ARGV[2]), tonumber(ARGV[3])
local tokens = tonumber(b[1]) or burst
local ts = tonumber(b[2]) or now
tokens = math.min(burst, tokens + (now - ts) * rate)
local ok = 0
if tokens >= 1 then tokens = tokens - 1; ok = 1 end
redis.call('HSET', KEYS[1], 't', tokens, 'ts', now)
redis.call('EXPIRE', KEYS[1], math.ceil(burst / rate) + 1)
return {ok, tostring((1 - tokens) / rate)}
"""


class RateLimiter:
    def __init__(self, rate_per_s: float, burst: int, redis_url: str | None = None) -> None:
        self.rate, self.burst = rate_per_s, burst
        self._lock = threading.Lock()
        self._buckets: dict[str, tuple[float, float]] = {}
        self._script = None
        if redis_url:
            import redis

            self._script = redis.Redis.from_url(redis_url, socket_timeout=1, socket_connect_timeout=1).register_script(_LUA)

    @property
    def remote(self) -> bool:
        """Whether acquire() talks to Redis (blocking I/O: call it off the event loop)."""
        return self._script is not None and self.rate > 0

    def acquire(self, tenant: str) -> float:
        """0 if the request may proceed, else the seconds to wait before the next one."""
        if self.rate <= 0:
            return 0.0
        now = time.time()
        if self._script is not None:
            import redis

            try:
                ok, wait = self._script(keys=[f"p3d:rate:{tenant}"], args=[self.rate, self.burst, now])
                return 0.0 if int(ok) else max(float(wait), 0.001)
            except (redis.RedisError, OSError):
                pass  # Redis is down: limit in this process rather than fail every request with a 500
        with self._lock:
            tokens, ts = self._buckets.get(tenant, (float(self.burst), now))
            tokens = min(self.burst, tokens + (now - ts) * self.rate)
            if tokens >= 1:
                self._buckets[tenant] = (tokens - 1, now)
                return 0.0
            self._buckets[tenant] = (tokens, now)
            return (1 - tokens) / self.rate
