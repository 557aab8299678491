//! Our messages on DDS: a RustDDS (de)serializer adapter over the hand-written CDR, the ROS 2
//! topic and type naming, and dVRK's QoS.

use std::marker::PhantomData;

use rustdds::no_key::{DataReader, DataWriter};
use rustdds::policy::{Durability, History, Reliability};
use rustdds::{QosPolicies, QosPolicyBuilder, RepresentationIdentifier, TopicKind};

use crate::msg::RosMessage;
use crate::DvrkError;

/// Connects a [`RosMessage`] to RustDDS readers and writers through our own CDR code, so the
/// bytes on the wire are the ones the golden tests check.
pub struct CdrAdapter<M>(PhantomData<M>);

impl<M: RosMessage> rustdds::no_key::SerializerAdapter<M> for CdrAdapter<M> {
    type Error = DvrkError;

    fn output_encoding() -> RepresentationIdentifier {
        RepresentationIdentifier::CDR_LE
    }

    fn to_bytes(value: &M) -> Result<rustdds::bytes::Bytes, DvrkError> {
        Ok(value.to_cdr_body().into())
    }
}

impl<M: RosMessage> rustdds::no_key::DeserializerAdapter<M> for CdrAdapter<M> {
    type Error = DvrkError;
    type Decoded = M;

    fn supported_encodings() -> &'static [RepresentationIdentifier] {
        &[RepresentationIdentifier::CDR_LE]
    }

    fn transform_decoded(decoded: M) -> M {
        decoded
    }
}

/// The decoder RustDDS calls for each sample.
pub struct CdrDecoder<M>(PhantomData<M>);

impl<M> Clone for CdrDecoder<M> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<M> Copy for CdrDecoder<M> {}

impl<'de, M: RosMessage> rustdds::no_key::Decode<'de, M> for CdrDecoder<M> {
    type Error = DvrkError;

    fn decode_bytes(self, body: &'de [u8], encoding: RepresentationIdentifier) -> Result<M, DvrkError> {
        if encoding != RepresentationIdentifier::CDR_LE {
            return Err(DvrkError::Encapsulation {
                message: M::FULL_NAME,
                found: encoding.to_bytes().to_vec(),
            });
        }
        M::from_cdr_body(body)
    }
}

impl<M: RosMessage> rustdds::no_key::DefaultDecoder<M> for CdrAdapter<M> {
    type Decoder = CdrDecoder<M>;
    const DECODER: CdrDecoder<M> = CdrDecoder(PhantomData);
}

/// A DDS reader of one ROS 2 message type.
pub type Reader<M> = DataReader<M, CdrAdapter<M>>;
/// A DDS writer of one ROS 2 message type.
pub type Writer<M> = DataWriter<M, CdrAdapter<M>>;

/// dVRK's QoS: reliable, volatile, keep-last `depth` (1 for commands, so a new goal replaces
/// an unsent one instead of queueing behind it).
pub fn dvrk_qos(depth: i32) -> QosPolicies {
    QosPolicyBuilder::new()
        .reliability(Reliability::Reliable {
            max_blocking_time: rustdds::Duration::from_millis(100),
        })
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth })
        .build()
}

/// ROS 2's sensor-data QoS for readers: best effort, volatile, keep-last `depth`. A best-effort
/// reader matches both best-effort writers (most camera drivers) and reliable ones.
pub fn sensor_reader_qos(depth: i32) -> QosPolicies {
    QosPolicyBuilder::new()
        .reliability(Reliability::BestEffort)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth })
        .build()
}

/// The DDS topic name of a ROS 2 topic: `/PSM1/measured_js` -> `rt/PSM1/measured_js`.
pub fn dds_topic_name(ros_topic: &str) -> String {
    format!("rt/{}", ros_topic.trim_start_matches('/'))
}

/// The DDS type name of a ROS 2 message: `sensor_msgs::msg::dds_::JointState_`.
pub fn dds_type_name<M: RosMessage>() -> String {
    format!("{}::msg::dds_::{}_", M::PACKAGE, M::NAME)
}

/// One DDS participant (a ROS 2 context) with the publisher and subscriber our topics use.
pub struct Participant {
    /// Kept so the participant lives as long as its readers and writers.
    _context: ros2_client::Context,
    participant: rustdds::DomainParticipant,
    publisher: rustdds::Publisher,
    subscriber: rustdds::Subscriber,
    device: String,
}

impl Participant {
    /// Joins DDS domain `domain_id` (ROS_DOMAIN_ID); `device` names errors.
    pub fn new(device: &str, domain_id: u16) -> Result<Self, DvrkError> {
        let link = |e: &dyn std::fmt::Display| DvrkError::Link {
            device: device.to_string(),
            message: e.to_string(),
        };
        let context = ros2_client::Context::with_options(ros2_client::ContextOptions::new().domain_id(domain_id))
            .map_err(|e| link(&e))?;
        let participant = context.domain_participant();
        let qos = dvrk_qos(1);
        let publisher = participant.create_publisher(&qos).map_err(|e| link(&e))?;
        let subscriber = participant.create_subscriber(&qos).map_err(|e| link(&e))?;
        Ok(Self {
            _context: context,
            participant,
            publisher,
            subscriber,
            device: device.to_string(),
        })
    }

    fn topic<M: RosMessage>(&self, ros_topic: &str, qos: &QosPolicies) -> Result<rustdds::Topic, DvrkError> {
        self.participant
            .create_topic(dds_topic_name(ros_topic), dds_type_name::<M>(), qos, TopicKind::NoKey)
            .map_err(|e| self.link(ros_topic, &e))
    }

    fn link(&self, ros_topic: &str, e: &dyn std::fmt::Display) -> DvrkError {
        DvrkError::Link {
            device: self.device.clone(),
            message: format!("{ros_topic}: {e}"),
        }
    }

    /// A reader of `ros_topic` keeping the last `depth` samples.
    pub fn reader<M: RosMessage + 'static>(&self, ros_topic: &str, depth: i32) -> Result<Reader<M>, DvrkError> {
        let qos = dvrk_qos(depth);
        let topic = self.topic::<M>(ros_topic, &qos)?;
        self.subscriber
            .create_datareader_no_key::<M, CdrAdapter<M>>(&topic, Some(qos))
            .map_err(|e| self.link(ros_topic, &e))
    }

    /// A reader of `ros_topic` with the given QoS (e.g. [`sensor_reader_qos`]).
    pub fn reader_with_qos<M: RosMessage + 'static>(
        &self,
        ros_topic: &str,
        qos: QosPolicies,
    ) -> Result<Reader<M>, DvrkError> {
        let topic = self.topic::<M>(ros_topic, &qos)?;
        self.subscriber
            .create_datareader_no_key::<M, CdrAdapter<M>>(&topic, Some(qos))
            .map_err(|e| self.link(ros_topic, &e))
    }

    /// A writer of `ros_topic` keeping the last `depth` samples.
    pub fn writer<M: RosMessage>(&self, ros_topic: &str, depth: i32) -> Result<Writer<M>, DvrkError> {
        self.writer_with_qos(ros_topic, dvrk_qos(depth))
    }

    /// A writer of `ros_topic` with the given QoS (e.g. a best-effort camera driver's).
    pub fn writer_with_qos<M: RosMessage>(&self, ros_topic: &str, qos: QosPolicies) -> Result<Writer<M>, DvrkError> {
        let topic = self.topic::<M>(ros_topic, &qos)?;
        self.publisher
            .create_datawriter_no_key::<M, CdrAdapter<M>>(&topic, Some(qos))
            .map_err(|e| self.link(ros_topic, &e))
    }
}

/// Takes every sample waiting in `reader`, newest last; a sample that fails to decode is
/// skipped and reported in the error list (a malformed message never stops the stream).
pub fn drain<M: RosMessage + 'static>(reader: &mut Reader<M>) -> (Vec<M>, Vec<String>) {
    let mut values = Vec::new();
    let mut errors = Vec::new();
    loop {
        match reader.take_next_sample() {
            Ok(Some(sample)) => values.push(sample.into_value()),
            Ok(None) => break,
            Err(e) => {
                errors.push(e.to_string());
                if errors.len() > 16 {
                    break;
                }
            }
        }
    }
    (values, errors)
}
