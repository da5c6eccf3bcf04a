"""The secure router's access-control policy: who may put what (docs/protocol.md, section "Access policy").

The rules, enforced by the router on what it receives (ingress):
- everyone may subscribe and query, on any key;
- only the identity in :data:`PUTS` may put a key, on every rig (``keyservo/*/<stream>``);
- every service may hold its own ``alive/<service>`` token and answer its own ``stats/<service>`` queryable;
- the ``router`` identity (a router-to-router link) may send anything;
- anything else is denied (``default_permission: deny``), so an unknown identity can only listen.

Egress (what the router forwards) is allowed for everyone: the permissions are decided where a
message enters, and an egress deny on a wildcard subject would also block the legitimate subscribers.
"""

from __future__ import annotations

from common import keys

ROUTER = "router"
OPERATOR = "operator"
SERVICES = ("camera", "inpaint", "detect", "track", "servo", "robot_sim", "recorder")
IDENTITIES = (*SERVICES, OPERATOR)

# identity -> the streams it alone may put (the recorder, like the operator's tools, owns no service output)
PUTS: dict[str, tuple[str, ...]] = {
    "camera": (keys.CAMERA_IMAGE, keys.CAMERA_TRUTH),
    "inpaint": (keys.INPAINT_IMAGE, keys.INPAINT_GOAL),
    "detect": (keys.DETECT_KEYPOINTS, keys.DETECT_GOAL, keys.SERVO_GOAL),
    "track": (keys.TRACK_KEYPOINTS,),
    "servo": (keys.SERVO_COMMAND, keys.SERVO_STATUS),
    "robot_sim": (keys.ROBOT_STATE, keys.ROBOT_STATUS),   # also the identity of a real arm's driver
    "recorder": (),
    OPERATOR: (keys.SERVO_GOAL, keys.GOAL_IMAGE),
}

ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
LISTEN_MESSAGES = ("declare_subscriber", "query", "liveliness_query", "declare_liveliness_subscriber")


def rig_key(stream: str) -> str:
    """``servo/command`` on every rig: ``keyservo/*/servo/command``."""
    return f"{keys.PREFIX}/*/{stream}"


def owners(stream: str) -> tuple[str, ...]:
    """The identities that may put ``stream``."""
    return tuple(ident for ident, streams in PUTS.items() if stream in streams)


def access_control() -> dict:
    """The router's ``access_control`` section (zenoh 1.x: rules, subjects by certificate CN, policies)."""
    rules = [
        {"id": "forward", "permission": "allow", "flows": ["egress"], "messages": list(ALL_MESSAGES),
         "key_exprs": ["**"]},
        {"id": "listen", "permission": "allow", "flows": ["ingress"], "messages": list(LISTEN_MESSAGES),
         "key_exprs": ["**"]},
        {"id": "router-link", "permission": "allow", "flows": ["ingress"], "messages": list(ALL_MESSAGES),
         "key_exprs": ["**"]},
    ]
    subjects = [{"id": "anyone"}, {"id": ROUTER, "cert_common_names": [ROUTER]}]
    policies = [{"id": "anyone-listens", "rules": ["forward", "listen"], "subjects": ["anyone"]},
                {"id": "router-link", "rules": ["router-link"], "subjects": [ROUTER]}]
    for ident in IDENTITIES:
        own = [f"put-{ident}"] if PUTS[ident] else []
        if own:
            rules.append({"id": f"put-{ident}", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                          "key_exprs": [rig_key(s) for s in PUTS[ident]]})
        if ident in SERVICES:
            rules.append({"id": f"alive-{ident}", "permission": "allow", "flows": ["ingress"],
                          "messages": ["liveliness_token"], "key_exprs": [rig_key(f"alive/{ident}")]})
            rules.append({"id": f"stats-{ident}", "permission": "allow", "flows": ["ingress"],
                          "messages": ["declare_queryable", "reply"], "key_exprs": [rig_key(f"stats/{ident}")]})
            own += [f"alive-{ident}", f"stats-{ident}"]
        subjects.append({"id": ident, "cert_common_names": [ident]})
        policies.append({"id": ident, "rules": own, "subjects": [ident]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
