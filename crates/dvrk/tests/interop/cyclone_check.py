# Manual check (see README.md): an independent DDS against dvrk::serve::ArmServer.
# Independent DDS (Cyclone) against our fake PSM1: read measured_js / operating_state, send "enable".
import time
from dataclasses import dataclass
from cyclonedds.domain import DomainParticipant
from cyclonedds.topic import Topic
from cyclonedds.sub import DataReader
from cyclonedds.pub import DataWriter
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import sequence, int32, uint32
import cyclonedds.idl.annotations as annotate
from cyclonedds.core import Qos, Policy

@dataclass
@annotate.final
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32

@dataclass
@annotate.final
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str

@dataclass
@annotate.final
class JointState(IdlStruct, typename="sensor_msgs::msg::dds_::JointState_"):
    header: Header
    name: sequence[str]
    position: sequence[float]
    velocity: sequence[float]
    effort: sequence[float]

@dataclass
@annotate.final
class OperatingState(IdlStruct, typename="crtk_msgs::msg::dds_::OperatingState_"):
    header: Header
    state: str
    is_homed: bool
    is_busy: bool

@dataclass
@annotate.final
class StringStamped(IdlStruct, typename="crtk_msgs::msg::dds_::StringStamped_"):
    header: Header
    string: str

qos = Qos(Policy.Reliability.Reliable(100_000_000), Policy.Durability.Volatile, Policy.History.KeepLast(1))
dp = DomainParticipant(0)
js = DataReader(dp, Topic(dp, "rt/PSM1/measured_js", JointState, qos=qos), qos=qos)
op = DataReader(dp, Topic(dp, "rt/PSM1/operating_state", OperatingState, qos=qos), qos=qos)
cmd = DataWriter(dp, Topic(dp, "rt/PSM1/state_command", StringStamped, qos=qos), qos=qos)
t0 = time.time(); got_js = None; states = []
sent = False
while time.time() - t0 < 12:
    for s in js.take(10): got_js = s
    for s in op.take(10):
        if not states or states[-1] != s.state: states.append(s.state)
    if got_js is not None and not sent and time.time() - t0 > 3:
        now = time.time()
        cmd.write(StringStamped(Header(Time(int(now), 0), ""), "enable")); sent = True
    if "ENABLED" in states: break
    time.sleep(0.01)
print("measured_js:", None if got_js is None else (got_js.name, [round(p, 6) for p in got_js.position], got_js.header.stamp))
print("operating states seen:", states)
