"""What security the Fast DDS of these wheels gives (docs/security.md): no DDS Security, so a
deployment is kept apart by domain id and network instead. These tests pin that finding, so that a
wheel update that brings the security plugins fails here and the decision is revisited."""

import os
import pathlib
import shutil
import subprocess
import sys

import pytest

pytestmark = pytest.mark.graph

GOVERNANCE = """<?xml version="1.0" encoding="UTF-8"?>
<dds><domain_access_rules><domain_rule>
  <domains><id_range><min>0</min><max>232</max></id_range></domains>
  <allow_unauthenticated_participants>false</allow_unauthenticated_participants>
  <enable_join_access_control>true</enable_join_access_control>
  <discovery_protection_kind>ENCRYPT</discovery_protection_kind>
  <liveliness_protection_kind>ENCRYPT</liveliness_protection_kind>
  <rtps_protection_kind>SIGN</rtps_protection_kind>
  <topic_access_rules><topic_rule><topic_expression>*</topic_expression>
    <enable_discovery_protection>true</enable_discovery_protection>
    <enable_liveliness_protection>true</enable_liveliness_protection>
    <enable_read_access_control>true</enable_read_access_control>
    <enable_write_access_control>true</enable_write_access_control>
    <metadata_protection_kind>ENCRYPT</metadata_protection_kind>
    <data_protection_kind>ENCRYPT</data_protection_kind>
  </topic_rule></topic_access_rules>
</domain_rule></domain_access_rules></dds>
"""
PERMISSIONS = """<?xml version="1.0" encoding="UTF-8"?>
<dds><permissions><grant name="{node}"><subject_name>CN={node}</subject_name>
  <validity><not_before>2020-01-01T00:00:00</not_before><not_after>2036-01-01T00:00:00</not_after></validity>
  <allow_rule><domains><id_range><min>0</min><max>232</max></id_range></domains>
    <publish><topics><topic>rt/ems/*</topic><topic>ros_discovery_info</topic></topics></publish>
    <subscribe><topics><topic>rt/ems/*</topic><topic>ros_discovery_info</topic></topics></subscribe>
  </allow_rule><default>DENY</default>
</grant></permissions></dds>
"""
# a plan publisher and a plan subscriber (prints how many plans it got)
TALK = """
import sys, time, rclpy
from ems_msgs.msg import BatteryPlan
mode, secs = sys.argv[1], float(sys.argv[2])
rclpy.init()
node = rclpy.create_node("plan_" + mode)
got = []
if mode == "pub":
    pub = node.create_publisher(BatteryPlan, "/ems/plan", 10)
    node.create_timer(0.1, lambda: pub.publish(BatteryPlan(origin_step=7, status="optimal")))
else:
    node.create_subscription(BatteryPlan, "/ems/plan", got.append, 10)
end = time.monotonic() + secs
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
print(len(got))
"""


def openssl(*args: str, cwd: pathlib.Path) -> None:
    proc = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True)
    assert proc.returncode == 0, f"openssl {' '.join(args)}: {proc.stderr}"


@pytest.fixture(scope="module")
def keystore(tmp_path_factory):
    """A complete, valid keystore in sros2's layout (CA, enclave /ems/community with its
    certificate, key, signed governance and permissions), made with the openssl CLI."""
    if shutil.which("openssl") is None:
        pytest.skip("the openssl CLI is needed to make a keystore")
    ks = tmp_path_factory.mktemp("keystore")
    enclave = ks / "enclaves" / "ems" / "community"
    enclave.mkdir(parents=True)
    openssl("ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", "ca.key.pem", cwd=ks)
    openssl(
        "req",
        "-x509",
        "-new",
        "-key",
        "ca.key.pem",
        "-days",
        "30",
        "-subj",
        "/CN=ems_ca",
        "-out",
        "ca.cert.pem",
        cwd=ks,
    )
    openssl(
        "ecparam",
        "-name",
        "prime256v1",
        "-genkey",
        "-noout",
        "-out",
        str(enclave / "key.pem"),
        cwd=ks,
    )
    openssl(
        "req",
        "-new",
        "-key",
        str(enclave / "key.pem"),
        "-subj",
        "/CN=community",
        "-out",
        "node.csr",
        cwd=ks,
    )
    openssl(
        "x509",
        "-req",
        "-in",
        "node.csr",
        "-CA",
        "ca.cert.pem",
        "-CAkey",
        "ca.key.pem",
        "-CAcreateserial",
        "-days",
        "30",
        "-out",
        str(enclave / "cert.pem"),
        cwd=ks,
    )
    for name in ("identity_ca.cert.pem", "permissions_ca.cert.pem"):
        shutil.copy(ks / "ca.cert.pem", enclave / name)
    (ks / "governance.xml").write_text(GOVERNANCE)
    (ks / "permissions.xml").write_text(PERMISSIONS.format(node="community"))
    for doc in ("governance", "permissions"):
        openssl(
            "smime",
            "-sign",
            "-text",
            "-in",
            f"{doc}.xml",
            "-signer",
            "ca.cert.pem",
            "-inkey",
            "ca.key.pem",
            "-out",
            str(enclave / f"{doc}.p7s"),
            cwd=ks,
        )
        openssl(
            "smime",
            "-verify",
            "-in",
            str(enclave / f"{doc}.p7s"),
            "-CAfile",
            "ca.cert.pem",
            "-out",
            os.devnull,
            cwd=ks,
        )
    return ks


def ros_env(domain: int, **extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROS_SECURITY_")}
    return {
        **env,
        "ROS_DOMAIN_ID": str(domain),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        **extra,
    }


def talk(pub_env: dict, sub_env: dict, secs: float = 4.0) -> int:
    """Plans the subscriber received from the publisher in ``secs`` (both started at once)."""
    sub = subprocess.Popen(
        [sys.executable, "-c", TALK, "sub", str(secs + 1)],
        env=sub_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    pub = subprocess.run(
        [sys.executable, "-c", TALK, "pub", str(secs)], env=pub_env, capture_output=True, text=True
    )
    out, err = sub.communicate(timeout=secs + 30)
    assert pub.returncode == 0 and sub.returncode == 0, pub.stderr + err
    return int(out.split()[-1])


def domain() -> int:
    return 101 + os.getpid() % 100


def test_ros_security_enable_is_refused_by_this_fast_dds(keystore):
    """rcl finds the enclave, and rmw_fastrtps refuses to create the node: Fast DDS was built
    without -DSECURITY=ON. Enforce or Permissive alike: no secured node can start."""
    for strategy in ("Enforce", "Permissive"):
        env = ros_env(
            domain(),
            ROS_SECURITY_ENABLE="true",
            ROS_SECURITY_STRATEGY=strategy,
            ROS_SECURITY_KEYSTORE=str(keystore),
            ROS_SECURITY_ENCLAVE_OVERRIDE="/ems/community",
        )
        proc = subprocess.run(
            [sys.executable, "-c", TALK, "pub", "0.1"], env=env, capture_output=True, text=True
        )
        assert proc.returncode != 0, strategy
        assert "Found security directory" in proc.stderr
        assert "This Fast DDS version doesn't have the security libraries" in proc.stderr, (
            proc.stderr
        )


def test_security_properties_in_a_profile_are_silently_ignored(keystore, tmp_path):
    """The same plugins asked for in a Fast DDS XML profile: no error, no security, and a node
    without any keystore reads every plan."""
    enclave = keystore / "enclaves" / "ems" / "community"
    props = {
        "dds.sec.auth.plugin": "builtin.PKI-DH",
        "dds.sec.auth.builtin.PKI-DH.identity_ca": f"file://{enclave}/identity_ca.cert.pem",
        "dds.sec.auth.builtin.PKI-DH.identity_certificate": f"file://{enclave}/cert.pem",
        "dds.sec.auth.builtin.PKI-DH.private_key": f"file://{enclave}/key.pem",
        "dds.sec.access.plugin": "builtin.Access-Permissions",
        "dds.sec.access.builtin.Access-Permissions.permissions_ca": f"file://{enclave}/permissions_ca.cert.pem",
        "dds.sec.access.builtin.Access-Permissions.governance": f"file://{enclave}/governance.p7s",
        "dds.sec.access.builtin.Access-Permissions.permissions": f"file://{enclave}/permissions.p7s",
        "dds.sec.crypto.plugin": "builtin.AES-GCM-GMAC",
    }
    profile = tmp_path / "secure.xml"
    profile.write_text(
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        '<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">'
        '<participant profile_name="secure" is_default_profile="true">'
        "<rtps><propertiesPolicy><properties>"
        + "".join(
            f"<property><name>{k}</name><value>{v}</value></property>" for k, v in props.items()
        )
        + "</properties></propertiesPolicy></rtps></participant></profiles>\n"
    )
    secured = ros_env(domain(), FASTRTPS_DEFAULT_PROFILES_FILE=str(profile))
    assert talk(secured, ros_env(domain())) > 10


def test_deployments_on_different_domains_do_not_meet():
    """What keeps two deployments apart here: their ROS_DOMAIN_IDs (and discovery range)."""
    assert talk(ros_env(domain()), ros_env(domain())) > 10
    assert talk(ros_env(domain()), ros_env(domain() + 1)) == 0
