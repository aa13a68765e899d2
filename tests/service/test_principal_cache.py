"""The per-process cache of authenticated keys: expiry, size bound, and no plaintext keys."""

from __future__ import annotations

from app.services.keys import Principal, PrincipalCache, hash_key


def test_entries_expire_after_the_ttl() -> None:
    now = [100.0]
    cache = PrincipalCache(ttl_s=1.0, clock=lambda: now[0])
    p = Principal("client", "key_1", 7, 3)
    cache.put("stc_secret", p)
    assert cache.get("stc_secret") == p
    assert cache.get("stc_other") is None
    now[0] = 100.999
    assert cache.get("stc_secret") == p
    now[0] = 101.0
    assert cache.get("stc_secret") is None


def test_zero_ttl_turns_it_off_and_clear_empties_it() -> None:
    off = PrincipalCache(ttl_s=0.0)
    off.put("k", Principal("admin", None, None))
    assert off.get("k") is None
    on = PrincipalCache(ttl_s=60.0)
    on.put("k", Principal("admin", None, None))
    on.clear()
    assert on.get("k") is None


def test_bounded_and_keyed_by_digest_not_by_key() -> None:
    cache = PrincipalCache(ttl_s=60.0, max_entries=2)
    for i in range(3):
        cache.put(f"key-{i}", Principal("client", f"id{i}", i))
    assert cache.get("key-0") is None and cache.get("key-2") is not None
    assert all(k != "key-2" for k in cache._entries) and hash_key("key-2") in cache._entries
