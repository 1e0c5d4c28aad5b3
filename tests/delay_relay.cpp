// A slowed transport for the recorder's tests: republishes every message of IN on OUT a fixed
// delay after its publication, with its DDS source timestamp (the publisher's write time) and
// its bytes unchanged. To the recorder's subscription OUT then looks like a transport that is
// DELAY seconds late (its latency, source to reception, is DELAY), which no rclpy process can
// fake: rclpy's publish stamps the time of its own write.
//
//   delay_relay DELAY_S IN OUT TYPE [IN OUT TYPE ...]
//   delay_relay 1.2 rt/slow/action rt/action sensor_msgs::msg::dds_::JointState_
//
// DDS names, as rmw_fastrtps spells them (topic "rt" + ROS name). Domain: ROS_DOMAIN_ID.
// Discovery as ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST: nothing leaves the machine. Prints "relaying" once every OUT writer has matched a reader; ends on SIGINT or
// SIGTERM. SIGSTOP freezes it: what came in meanwhile waits in its port and goes out late.
#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/publisher/DataWriter.hpp>
#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/DataReaderListener.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/topic/TopicDataType.hpp>
#include <fastdds/dds/topic/TypeSupport.hpp>
#include <fastdds/rtps/transport/shared_mem/SharedMemTransportDescriptor.h>
#include <fastdds/rtps/transport/UDPv4TransportDescriptor.h>
#include <fastrtps/utils/IPLocator.h>

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <deque>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

using namespace eprosima::fastdds::dds;
using eprosima::fastrtps::rtps::SerializedPayload_t;
using eprosima::fastrtps::rtps::InstanceHandle_t;

struct Raw {
  std::vector<unsigned char> bytes;  // CDR, its encapsulation header included
};

// A message as its bytes: whatever the type, it is copied, never decoded.
class RawType : public TopicDataType {
 public:
  explicit RawType(const std::string& name) {
    setName(name.c_str());
    m_typeSize = 65536;
    m_isGetKeyDefined = false;
  }
  bool serialize(void* data, SerializedPayload_t* payload) override {
    auto* raw = static_cast<Raw*>(data);
    if (raw->bytes.size() > payload->max_size) payload->reserve(raw->bytes.size());
    std::memcpy(payload->data, raw->bytes.data(), raw->bytes.size());
    payload->length = static_cast<uint32_t>(raw->bytes.size());
    payload->encapsulation = raw->bytes.size() > 1 && raw->bytes[1] == 0 ? 0 : 1;
    return true;
  }
  bool deserialize(SerializedPayload_t* payload, void* data) override {
    auto* raw = static_cast<Raw*>(data);
    raw->bytes.assign(payload->data, payload->data + payload->length);
    return true;
  }
  std::function<uint32_t()> getSerializedSizeProvider(void* data) override {
    auto size = static_cast<uint32_t>(static_cast<Raw*>(data)->bytes.size());
    return [size]() { return size; };
  }
  void* createData() override { return new Raw(); }
  void deleteData(void* data) override { delete static_cast<Raw*>(data); }
  bool getKey(void*, InstanceHandle_t*, bool) override { return false; }
};

struct Pending {
  int64_t due_ns;  // publication + delay, system clock
  eprosima::fastrtps::Time_t source;
  Raw raw;
};

static std::atomic<bool> g_stop{false};
static void on_signal(int) { g_stop = true; }

static int64_t now_ns() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(
             std::chrono::system_clock::now().time_since_epoch()).count();
}

class Relay : public DataReaderListener {
 public:
  Relay(DataWriter* writer, int64_t delay_ns) : writer_(writer), delay_ns_(delay_ns) {
    sender_ = std::thread([this] { send(); });
  }
  ~Relay() override {
    { std::lock_guard<std::mutex> lock(mutex_); done_ = true; }
    cv_.notify_all();
    sender_.join();
  }
  void on_data_available(DataReader* reader) override {
    Raw raw;
    SampleInfo info;
    while (reader->take_next_sample(&raw, &info) == ReturnCode_t::RETCODE_OK) {
      if (!info.valid_data) continue;
      const auto& ts = info.source_timestamp;
      int64_t source_ns = static_cast<int64_t>(ts.seconds()) * 1000000000LL + ts.nanosec();
      Pending p{source_ns + delay_ns_, eprosima::fastrtps::Time_t(ts.seconds(), ts.nanosec()),
                std::move(raw)};
      {
        std::lock_guard<std::mutex> lock(mutex_);
        queue_.push_back(std::move(p));
      }
      cv_.notify_all();
      raw = Raw();
    }
  }

 private:
  void send() {
    std::unique_lock<std::mutex> lock(mutex_);
    while (!done_) {
      if (queue_.empty()) {
        cv_.wait(lock);
        continue;
      }
      int64_t wait = queue_.front().due_ns - now_ns();
      if (wait > 0) {
        cv_.wait_for(lock, std::chrono::nanoseconds(wait));
        continue;
      }
      Pending p = std::move(queue_.front());
      queue_.pop_front();
      lock.unlock();
      writer_->write_w_timestamp(&p.raw, HANDLE_NIL, p.source);
      lock.lock();
    }
  }

  DataWriter* writer_;
  int64_t delay_ns_;
  std::mutex mutex_;
  std::condition_variable cv_;
  std::deque<Pending> queue_;
  bool done_ = false;
  std::thread sender_;
};

int main(int argc, char** argv) {
  if (argc < 5 || (argc - 2) % 3 != 0) {
    std::fprintf(stderr, "usage: %s DELAY_S IN OUT TYPE [IN OUT TYPE ...]\n", argv[0]);
    return 2;
  }
  std::signal(SIGINT, on_signal);
  std::signal(SIGTERM, on_signal);
  const int64_t delay_ns = static_cast<int64_t>(std::atof(argv[1]) * 1e9);
  const char* domain_env = std::getenv("ROS_DOMAIN_ID");
  const int domain = domain_env ? std::atoi(domain_env) : 0;

  // What rmw_fastrtps does for ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST: no multicast,
  // discovery by unicast to 127.0.0.1's participant ports, data over shared memory.
  DomainParticipantQos pqos;
  pqos.name("athena_delay_relay");
  pqos.wire_protocol().builtin.metatrafficMulticastLocatorList.clear();
  pqos.wire_protocol().builtin.metatrafficUnicastLocatorList.push_back(
      eprosima::fastrtps::rtps::Locator_t());
  auto shm = std::make_shared<eprosima::fastdds::rtps::SharedMemTransportDescriptor>();
  shm->segment_size(16 * 1024 * 1024);
  shm->port_queue_capacity(8192);  // a freeze of a few seconds at control rates fits
  auto udp = std::make_shared<eprosima::fastdds::rtps::UDPv4TransportDescriptor>();
  udp->maxInitialPeersRange = 32;
  udp->interfaceWhiteList.emplace_back("127.0.0.1");
  pqos.transport().use_builtin_transports = false;
  pqos.transport().user_transports.push_back(shm);
  pqos.transport().user_transports.push_back(udp);
  eprosima::fastrtps::rtps::Locator_t peer;
  eprosima::fastrtps::rtps::IPLocator::setIPv4(peer, "127.0.0.1");
  pqos.wire_protocol().builtin.initialPeersList.push_back(peer);
  DomainParticipant* participant =
      DomainParticipantFactory::get_instance()->create_participant(domain, pqos);
  if (participant == nullptr) return 1;
  Subscriber* subscriber = participant->create_subscriber(SUBSCRIBER_QOS_DEFAULT);
  Publisher* publisher = participant->create_publisher(PUBLISHER_QOS_DEFAULT);

  std::map<std::string, TypeSupport> types;
  std::vector<DataWriter*> writers;
  std::vector<std::unique_ptr<Relay>> relays;
  for (int i = 2; i + 2 < argc; i += 3) {
    const std::string in = argv[i], out = argv[i + 1], type = argv[i + 2];
    if (!types.count(type)) {
      types.emplace(type, TypeSupport(new RawType(type)));
      types.at(type).register_type(participant);
    }
    Topic* in_topic = participant->create_topic(in, type, TOPIC_QOS_DEFAULT);
    Topic* out_topic = participant->create_topic(out, type, TOPIC_QOS_DEFAULT);
    DataWriterQos wqos = DATAWRITER_QOS_DEFAULT;
    wqos.reliability().kind = RELIABLE_RELIABILITY_QOS;
    wqos.durability().kind = VOLATILE_DURABILITY_QOS;
    wqos.history().kind = KEEP_ALL_HISTORY_QOS;
    wqos.endpoint().history_memory_policy =
        eprosima::fastrtps::rtps::DYNAMIC_RESERVE_MEMORY_MODE;
    DataWriter* writer = publisher->create_datawriter(out_topic, wqos);
    DataReaderQos rqos = DATAREADER_QOS_DEFAULT;
    rqos.reliability().kind = RELIABLE_RELIABILITY_QOS;
    rqos.durability().kind = VOLATILE_DURABILITY_QOS;
    rqos.history().kind = KEEP_ALL_HISTORY_QOS;
    rqos.endpoint().history_memory_policy =
        eprosima::fastrtps::rtps::DYNAMIC_RESERVE_MEMORY_MODE;
    if (writer == nullptr) return 1;
    relays.push_back(std::make_unique<Relay>(writer, delay_ns));
    if (subscriber->create_datareader(in_topic, rqos, relays.back().get()) == nullptr) return 1;
    writers.push_back(writer);
  }
  // Ready once every writer has a reader on OUT (the recorder), at most 30 s.
  auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(30);
  for (bool matched = false; !matched && !g_stop;) {
    matched = true;
    for (DataWriter* w : writers) {
      PublicationMatchedStatus status;
      w->get_publication_matched_status(status);
      matched = matched && status.current_count > 0;
    }
    if (!matched && std::chrono::steady_clock::now() > deadline) {
      std::fprintf(stderr, "delay_relay: no reader on an output topic\n");
      return 1;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  std::printf("relaying\n");
  std::fflush(stdout);
  while (!g_stop) std::this_thread::sleep_for(std::chrono::milliseconds(50));
  participant->delete_contained_entities();
  relays.clear();
  DomainParticipantFactory::get_instance()->delete_participant(participant);
  return 0;
}
