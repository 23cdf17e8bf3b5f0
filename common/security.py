"""Zenoh authentication and access control for a bench on a shared network.

The router checks a user/password dictionary (one ``user:password`` per line)
and enforces an access-control policy derived from the wiring table
(``common.topics``), default deny:

- each topic may be published only by its publisher and subscribed only by its
  subscribers: only the operator may publish set-points and injections, only
  the plant frames, and the controllers cannot subscribe to the ground truth;
- every service may declare its own liveliness token and watch the others'.

Services authenticate with their service name as user name. A subscription
wider than what a subject may receive is refused by Zenoh as a whole.
"""

from __future__ import annotations

import secrets
from pathlib import Path

from common import topics

SERVICE_USERS = topics.SERVICES
"""Every service logs in as itself."""


def _keys(bench_id: str, topic: topics.Topic, service: str | None) -> str:
    if topic.per_service:
        return topics.key(bench_id, topic.name, service or topics.ANY_SERVICE)
    return topics.key(bench_id, topic.name)


def access_policy(bench_id: str) -> dict:
    """The ``access_control`` section of the router's configuration for ``bench_id``."""
    rules: list[dict] = []
    grants: dict[str, list[str]] = {user: [] for user in SERVICE_USERS}

    def rule(rule_id: str, messages: list[str], flows: list[str], key_exprs: list[str], users) -> None:
        rules.append({"id": rule_id, "messages": messages, "flows": flows, "permission": "allow",
                      "key_exprs": key_exprs})
        for user in users:
            grants[user].append(rule_id)

    for topic in topics.TOPICS.values():
        publishers = SERVICE_USERS if topic.publisher == topics.ANY_SERVICE else (topic.publisher,)
        for user in publishers:
            key = [_keys(bench_id, topic, user)]
            # a publisher sends puts in and hears of the subscriptions it serves
            rule(f"pub-{topic.name}-{user}", ["put"], ["ingress"], key, [user])
            rule(f"pub-interest-{topic.name}-{user}", ["declare_subscriber"], ["egress"], key, [user])
        key = [_keys(bench_id, topic, None)]
        # a subscriber declares its subscription and is sent the puts; it may not put
        rule(f"sub-{topic.name}", ["declare_subscriber"], ["ingress"], key, topic.subscribers)
        rule(f"recv-{topic.name}", ["put"], ["egress"], key, topic.subscribers)
    alive_all = [topics.liveliness_key(bench_id, topics.ANY_SERVICE)]
    for user in SERVICE_USERS:
        rule(f"alive-{user}", ["liveliness_token"], ["ingress"], [topics.liveliness_key(bench_id, user)], [user])
    rule("watch-alive", ["declare_liveliness_subscriber", "liveliness_query"], ["ingress"], alive_all, SERVICE_USERS)
    rule("hear-alive", ["liveliness_token", "reply"], ["egress"], alive_all, SERVICE_USERS)
    subjects = [{"id": f"subject-{user}", "usernames": [user]} for user in SERVICE_USERS]
    policies = [{"rules": grants[user], "subjects": [f"subject-{user}"]} for user in SERVICE_USERS if grants[user]]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def write_users(path: str | Path, passwords: dict[str, str] | None = None) -> dict[str, str]:
    """Write a router dictionary file; random passwords for every service unless given."""
    passwords = passwords or {user: secrets.token_urlsafe(18) for user in SERVICE_USERS}
    for user, password in passwords.items():
        if ":" in user or "\n" in user or "\n" in password:
            raise ValueError(f"user {user!r}: names and passwords may not contain ':' or newlines")
    Path(path).write_text("".join(f"{u}:{p}\n" for u, p in passwords.items()))
    Path(path).chmod(0o600)
    return passwords


def read_users(path: str | Path) -> dict[str, str]:
    """Read a dictionary file (``user:password`` lines); ValueError for a malformed line."""
    out: dict[str, str] = {}
    for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise ValueError(f"{path}:{number}: expected user:password")
        out[user] = password
    return out
