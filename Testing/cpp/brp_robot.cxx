// A small BRP robot controller (the robot side of the ProstateBRP OpenIGTLink workflow, NA-MIC 2013,
// with the later NPOS extension and queries) written against the OpenIGTLink C++ library, for the
// interop tests.
//
//   brp_robot <port> [--ack-delay-ms N] [--completion-delay-ms N]
//                    [--reachable-name REACHABLE_TARGET|TARGET] [--move-steps N]
//                    [--workspace-mm R] [--not-ready] [--travel-ms N]
//
// It listens on 127.0.0.1:<port> (0: any free port), prints "listening <port>", serves one connection and
// exits when the client closes it. Every message received and sent is printed as one line:
//   recv STRING CMD_0001 START_UP              send STRING ACK_0001 START_UP
//   send STATUS CURRENT_STATUS 1 START_UP      send STATUS START_UP 1
//   recv TRANSFORM CLB_0004 rigid t=0,0,0      send TRANSFORM ACK_0004 rigid t=0,0,0
// A STATUS line is "<name> <code> [<error name>] ["status string"]"; a message with a bad CRC is
// printed with "crc-error" and otherwise ignored; one read as header version 2 carries " v2".
// Its own events are lines too: "start-up <n>" (the n-th START_UP of the connection), and with
// --travel-ms "travel start <N> ms", "travel stopped in <phase> after <t> of <N> ms", "travel
// resumed at <t> of <N> ms", "travel arrived <t> ms after the TGT". Messages it does not take are
// "ignored ..." lines.
//
// Behaviour. Nothing is sent on connect; the phase is UNDEFINED until a command. STRING CMD_<id> =
// phase: STRING ACK_<id> = phase after the ACK delay, then STATUS CURRENT_STATUS (code 1, error
// name = the phase), then
//   START_UP        STATUS START_UP 1 after the completion delay (13 with --not-ready);
//                   forgets calibration and target
//   PLANNING        nothing more
//   CALIBRATION     nothing more; TRANSFORM CLB_<id> is echoed as ACK_<id>, then STATUS CALIBRATION
//                   1 (10 if the matrix is not rigid, 13 outside CALIBRATION)
//   TARGETING       STATUS TARGETING 1 (13 before a calibration); TRANSFORM TGT_<id> is echoed as
//                   ACK_<id>, then STATUS TARGET 1 and the reachable target as a TRANSFORM named
//                   by --reachable-name (10 if not rigid or farther than --workspace-mm from the
//                   origin, 13 outside a completed TARGETING). With --travel-ms N the robot then
//                   travels to its targeting position (the target) in N ms, whatever the distance,
//                   and only while in TARGETING: any other phase stops it where it is, TARGETING
//                   again resumes it; a new TGT starts it again from where the robot is.
//   MOVE_TO_TARGET  13 without a target or after MANUAL/STOP/EMERGENCY. Before the travel arrived
//                   STATUS MOVE_TO_TARGET 13 NOT_READY then a TRANSFORM CURRENT_POSITION; the robot
//                   is in MOVE_TO_TARGET all the same and stands still. Else it "inserts":
//                   --move-steps TRANSFORM CURRENT_POSITION spread over the completion delay, then
//                   STATUS MOVE_TO_TARGET 1 (with --reachable-name TARGET one more CURRENT_POSITION
//                   after it, as the reference robot does). While it inserts each TRANSFORM
//                   NPOS_<id> is echoed as ACK_<id> followed by a TRANSFORM CURRENT_POSITION.
//   STOP, EMERGENCY, MANUAL   end any move at once; STATUS <phase> 1
// Unknown phases get no answer. Queries, in any phase, a STRING whose device name or text is:
//   CURRENT_POSITION  TRANSFORM CURRENT_POSITION, STRING IS_IN_TARGETING_POS "1"/"0" (a target
//                     and the travel to it done), STRING HAS_REACHED_TARGET "1"/"0" (the insertion
//                     completed)
//   CURRENT_STATUS    STATUS <phase> 1
//   RETRACT_NEEDLE    STATUS RETRACT_NEEDLE 1 while inserting or after it in MOVE_TO_TARGET, else 13
// Any other STRING is answered STATUS ACK_<name> 0 (as BRPRobotComm does). GET_STATUS and
// GET_TRANSFORM are answered with CURRENT_STATUS and CURRENT_POSITION. Replies go out in order: a
// reply never overtakes an earlier one still waiting for its delay (a query's answer says what
// held when the query came). Everything sent uses header version 1 (the library's only one);
// received messages are read with the library's CRC check (Unpack(1)); a version-2 message has
// its CRC checked over the whole body and its content (without extended header and metadata)
// decoded by the library.
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <unistd.h>

#include "igtlMessageHeader.h"
#include "igtlServerSocket.h"
#include "igtlStatusMessage.h"
#include "igtlStringMessage.h"
#include "igtlTransformMessage.h"
#include "igtl_util.h"

typedef std::chrono::steady_clock Clock;

namespace
{

struct Options
{
  int port = -1;
  int ackDelayMs = 200;
  int completionDelayMs = 500;
  int moveSteps = 10;
  double workspaceMm = 1000.0;
  bool notReady = false;
  int travelMs = 0;
  std::string reachableName = "REACHABLE_TARGET";
};

struct Matrix
{
  float m[4][4];
};

Matrix Identity()
{
  Matrix a;
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j)
      a.m[i][j] = (i == j) ? 1.0f : 0.0f;
  return a;
}

bool Rigid(const Matrix& a)
{
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j)
      if (!std::isfinite(a.m[i][j])) return false;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      {
      double dot = 0.0;   // columns i and j of the rotation
      for (int k = 0; k < 3; ++k) dot += (double)a.m[k][i] * a.m[k][j];
      if (std::fabs(dot - (i == j ? 1.0 : 0.0)) > 1e-4) return false;
      }
  const float (*r)[4] = a.m;
  double det = r[0][0] * ((double)r[1][1] * r[2][2] - (double)r[1][2] * r[2][1])
             - r[0][1] * ((double)r[1][0] * r[2][2] - (double)r[1][2] * r[2][0])
             + r[0][2] * ((double)r[1][0] * r[2][1] - (double)r[1][1] * r[2][0]);
  return det > 0.0 && r[3][0] == 0.0f && r[3][1] == 0.0f && r[3][2] == 0.0f && r[3][3] == 1.0f;
}

// The pose a fraction `f` of the way from `from` to `to`: the orientation of `to`, the position on
// the straight line.
Matrix Between(const Matrix& from, const Matrix& to, double f)
{
  Matrix m = to;
  for (int i = 0; i < 3; ++i) m.m[i][3] = (float)(from.m[i][3] + f * (to.m[i][3] - from.m[i][3]));
  return m;
}

double Ms(Clock::duration d)
{
  return std::chrono::duration<double, std::milli>(d).count();
}

std::string MsText(double ms)
{
  return std::to_string((long long)std::llround(ms));
}

std::string Describe(const Matrix& a)
{
  char buf[128];
  snprintf(buf, sizeof buf, "%s t=%.6g,%.6g,%.6g", Rigid(a) ? "rigid" : "not-rigid",
           a.m[0][3], a.m[1][3], a.m[2][3]);
  return buf;
}

// A message read from the navigation side, decoded by the reader thread.
struct Incoming
{
  bool closed = false;
  std::string type, name, text;   // text: STRING content, STATUS error name
  int version = 1;
  bool crcOk = false;
  int code = 0;
  Matrix matrix;
};

// A message waiting for its time to go out.
struct Outgoing
{
  Clock::time_point due;
  std::string type, name, text, errorName, statusString;
  int code = 0;
  Matrix matrix;
  bool motion = false;   // part of a move: dropped by STOP, EMERGENCY, MANUAL
};

std::mutex printMutex;   // held while a line is printed and, for "send", while the message goes out

void PrintLine(const std::string& line)   // with printMutex held
{
  fputs(line.c_str(), stdout);
  fputc('\n', stdout);
  fflush(stdout);
}

void Say(const std::string& line)
{
  std::lock_guard<std::mutex> print(printMutex);
  PrintLine(line);
}

unsigned long long BigEndian(const unsigned char* p, int n)
{
  unsigned long long v = 0;
  for (int i = 0; i < n; ++i) v = (v << 8) | p[i];
  return v;
}

void PutBigEndian(unsigned char* p, int n, unsigned long long v)
{
  for (int i = n - 1; i >= 0; --i) { p[i] = (unsigned char)(v & 0xff); v >>= 8; }
}

bool ReceiveFully(igtl::Socket* socket, void* data, int length)
{
  if (length == 0) return true;
  return socket->Receive(data, length) == length;
}

// Copies `body` into the message `msg` set up from `header`, unpacks it with the CRC check.
template <class T>
typename T::Pointer Decode(igtl::MessageHeader* header, const std::vector<unsigned char>& body, bool& crcOk)
{
  typename T::Pointer msg = T::New();
  msg->SetMessageHeader(header);
  msg->AllocatePack();
  if ((size_t)msg->GetPackBodySize() != body.size()) { crcOk = false; return msg; }
  if (!body.empty()) memcpy(msg->GetPackBodyPointer(), &body[0], body.size());
  crcOk = (msg->Unpack(1) & igtl::MessageHeader::UNPACK_BODY) != 0;
  return msg;
}

// Reads one message; false when the connection ended.
bool ReadMessage(igtl::Socket* socket, Incoming& in)
{
  igtl::MessageHeader::Pointer header = igtl::MessageHeader::New();
  header->InitPack();
  unsigned char* raw = (unsigned char*)header->GetPackPointer();
  const int headerSize = header->GetPackSize();
  if (!ReceiveFully(socket, raw, headerSize)) return false;
  in.version = (int)BigEndian(raw, 2);
  const unsigned long long bodySize = BigEndian(raw + 42, 8);
  if (bodySize > (1ull << 30)) return false;   // not a message we can follow: give up the link
  std::vector<unsigned char> body((size_t)bodySize);
  if (bodySize > 0 && !ReceiveFully(socket, &body[0], (int)bodySize)) return false;

  bool framingOk = true;
  if (in.version == 2)
    {
    // Version 2: extended header, content, metadata header and metadata; the CRC covers them all.
    // Check it here, then give the library a version-1 header for the content alone.
    const unsigned long long crc = BigEndian(raw + 50, 8);
    framingOk = bodySize >= 12 && crc64(body.empty() ? NULL : &body[0], bodySize, 0) == crc;
    if (framingOk)
      {
      const unsigned long long extSize = BigEndian(&body[0], 2);
      const unsigned long long metaHeaderSize = BigEndian(&body[2], 2);
      const unsigned long long metaSize = BigEndian(&body[4], 4);
      framingOk = extSize >= 12 && extSize + metaHeaderSize + metaSize <= bodySize;
      if (framingOk)
        {
        std::vector<unsigned char> content(body.begin() + extSize, body.end() - (metaHeaderSize + metaSize));
        body.swap(content);
        PutBigEndian(raw, 2, 1);
        PutBigEndian(raw + 42, 8, body.size());
        PutBigEndian(raw + 50, 8, crc64(body.empty() ? NULL : &body[0], body.size(), 0));
        }
      }
    }
  header->Unpack();
  in.type = header->GetDeviceType();
  in.name = header->GetDeviceName();
  if (!framingOk) { in.crcOk = false; return true; }

  if (in.type == "STRING")
    {
    igtl::StringMessage::Pointer msg = Decode<igtl::StringMessage>(header, body, in.crcOk);
    if (in.crcOk) in.text = msg->GetString();
    }
  else if (in.type == "TRANSFORM")
    {
    igtl::TransformMessage::Pointer msg = Decode<igtl::TransformMessage>(header, body, in.crcOk);
    if (in.crcOk) msg->GetMatrix(in.matrix.m);
    }
  else if (in.type == "STATUS")
    {
    igtl::StatusMessage::Pointer msg = Decode<igtl::StatusMessage>(header, body, in.crcOk);
    if (in.crcOk) { in.code = msg->GetCode(); in.text = msg->GetErrorName(); }
    }
  else
    {
    // Queries (GET_STATUS, GET_TRANSFORM) have no body; other types are only listed.
    in.crcOk = crc64(body.empty() ? NULL : &body[0], body.size(), 0) == BigEndian(raw + 50, 8);
    }
  return true;
}

std::string DescribeIncoming(const Incoming& in)
{
  std::string line = "recv " + in.type + " " + in.name;
  if (in.version != 1) line += " v" + std::to_string(in.version);
  if (!in.crcOk) return line + " crc-error";
  if (in.type == "STRING") line += " " + in.text;
  else if (in.type == "TRANSFORM") line += " " + Describe(in.matrix);
  else if (in.type == "STATUS") line += " " + std::to_string(in.code) + (in.text.empty() ? "" : " " + in.text);
  return line;
}

class Robot
{
public:
  Robot(const Options& options, igtl::Socket* socket) : opt(options), socket(socket)
  {
    position = travelFrom = Identity();
    target = Identity();
  }

  // The reader thread: decode messages as they arrive and hand them to the main loop.
  void ReadLoop()
  {
    for (;;)
      {
      Incoming in;
      const bool ok = ReadMessage(socket, in);
      if (ok)
        {
        std::lock_guard<std::mutex> print(printMutex);
        PrintLine(DescribeIncoming(in));
        }
      in.closed = !ok;
      {
      std::lock_guard<std::mutex> lock(queueMutex);
      inbox.push_back(in);
      }
      wake.notify_one();
      if (!ok) return;
      }
  }

  // The main loop: handle what came in, send what is due. Returns when the client closed.
  // The outbox and the robot's state belong to this thread; the lock guards the inbox only.
  void Run()
  {
    for (;;)
      {
      std::deque<Incoming> batch;
      {
      std::unique_lock<std::mutex> lock(queueMutex);
      // woken by a message, the next reply due, or the travel's arrival
      bool timed = !outbox.empty();
      Clock::time_point until = timed ? outbox.front().due : Clock::time_point();
      if (Moving() && (!timed || Arrival() < until)) { until = Arrival(); timed = true; }
      if (!timed) wake.wait(lock, [this] { return !inbox.empty(); });
      else wake.wait_until(lock, until, [this] { return !inbox.empty(); });
      batch.swap(inbox);
      }
      for (size_t i = 0; i < batch.size(); ++i)
        {
        if (batch[i].closed) { Say("closed"); return; }
        if (batch[i].crcOk) Handle(batch[i]);
        }
      UpdateTravel(Clock::now());
      while (!outbox.empty() && outbox.front().due <= Clock::now())
        {
        Outgoing out = outbox.front();
        outbox.pop_front();
        Send(out);
        }
      }
  }

private:
  const Options opt;
  igtl::Socket* socket;
  std::mutex queueMutex;
  std::condition_variable wake;
  std::deque<Incoming> inbox;
  std::deque<Outgoing> outbox;   // in due order

  std::string phase = "UNDEFINED";
  bool calibrated = false;
  bool targetingDone = false;   // TARGETING completed with code 1: a TGT may come
  bool hasTarget = false;
  bool halted = false;          // MANUAL, STOP or EMERGENCY since the last target
  bool inserting = false;       // MOVE_TO_TARGET taken in the targeting position: NPOS are answered
  bool reached = false;         // the insertion completed (STATUS MOVE_TO_TARGET 1 went out)
  int startUps = 0;
  Matrix position, target;

  // The travel to the targeting position (--travel-ms), from travelFrom to the target.
  bool travelling = false;      // a TGT set a targeting position not reached yet
  double travelledMs = 0.0;     // of opt.travelMs
  Matrix travelFrom;
  Clock::time_point legStart;   // when it last started or resumed moving (in TARGETING)
  Clock::time_point targetAt;   // the TGT that started it

  bool Moving() const { return travelling && phase == "TARGETING"; }

  Clock::time_point Arrival() const
  {
    return legStart + std::chrono::duration_cast<Clock::duration>(
                          std::chrono::duration<double, std::milli>(opt.travelMs - travelledMs));
  }

  // Brings the travel up to `now`: the time moved, the position, the arrival.
  void UpdateTravel(Clock::time_point now)
  {
    if (!Moving()) return;
    travelledMs += Ms(now - legStart);
    legStart = now;
    if (travelledMs >= opt.travelMs)
      {
      travelledMs = opt.travelMs;
      travelling = false;
      }
    position = Between(travelFrom, target, travelledMs / opt.travelMs);
    if (!travelling) Say("travel arrived " + MsText(Ms(now - targetAt)) + " ms after the TGT");
  }

  bool InTargetingPosition() const { return hasTarget && !travelling; }

  std::string TravelText() const
  {
    return MsText(travelledMs) + " of " + std::to_string(opt.travelMs) + " ms";
  }

  // Queues a message `delayMs` after the last one queued (or now, if later).
  Outgoing& Queue(const std::string& type, const std::string& name, int delayMs)
  {
    Clock::time_point due = Clock::now();
    if (!outbox.empty() && outbox.back().due > due) due = outbox.back().due;
    due += std::chrono::milliseconds(delayMs);
    outbox.push_back(Outgoing());
    Outgoing& out = outbox.back();
    out.due = due;
    out.type = type;
    out.name = name;
    return out;
  }

  void QueueString(const std::string& name, const std::string& text, int delayMs)
  {
    Queue("STRING", name, delayMs).text = text;
  }

  void QueueStatus(const std::string& name, int code, const std::string& errorName,
                   const std::string& statusString, int delayMs)
  {
    Outgoing& out = Queue("STATUS", name, delayMs);
    out.code = code;
    out.errorName = errorName;
    out.statusString = statusString;
  }

  void QueueTransform(const std::string& name, const Matrix& m, int delayMs, bool motion = false)
  {
    Outgoing& out = Queue("TRANSFORM", name, delayMs);
    out.matrix = m;
    out.motion = motion;
  }

  void CancelMotion()
  {
    std::deque<Outgoing> kept;
    for (size_t i = 0; i < outbox.size(); ++i)
      if (!outbox[i].motion) kept.push_back(outbox[i]);
    outbox.swap(kept);
  }

  void Send(const Outgoing& out)
  {
    igtl::TimeStamp::Pointer ts = igtl::TimeStamp::New();
    ts->GetTime();
    igtl::MessageBase::Pointer msg;
    std::string line = "send " + out.type + " " + out.name;
    if (out.type == "STRING")
      {
      igtl::StringMessage::Pointer s = igtl::StringMessage::New();
      s->SetString(out.text.c_str());
      msg = s;
      line += " " + out.text;
      }
    else if (out.type == "STATUS")
      {
      igtl::StatusMessage::Pointer s = igtl::StatusMessage::New();
      s->SetCode(out.code);
      s->SetSubCode(0);
      s->SetErrorName(out.errorName.c_str());
      s->SetStatusString(out.statusString.c_str());
      msg = s;
      line += " " + std::to_string(out.code);
      if (!out.errorName.empty()) line += " " + out.errorName;
      if (!out.statusString.empty()) line += " \"" + out.statusString + "\"";
      }
    else
      {
      igtl::TransformMessage::Pointer t = igtl::TransformMessage::New();
      Matrix m = out.matrix;
      t->SetMatrix(m.m);
      msg = t;
      line += " " + Describe(out.matrix);
      if (out.motion && out.name == "CURRENT_POSITION") position = out.matrix;
      }
    if (out.motion && out.type == "STATUS" && out.name == "MOVE_TO_TARGET" && out.code == 1) reached = true;
    msg->SetDeviceName(out.name.c_str());
    msg->SetTimeStamp(ts);
    msg->Pack();
    std::lock_guard<std::mutex> print(printMutex);
    PrintLine(line);   // before the bytes go out: an answer to them cannot be printed first
    if (!socket->Send(msg->GetPackPointer(), msg->GetPackSize()))
      PrintLine("send-failed " + out.name);
  }

  static bool IsPhase(const std::string& s)
  {
    static const char* phases[] = {"START_UP", "PLANNING", "CALIBRATION", "TARGETING",
                                   "MOVE_TO_TARGET", "MANUAL", "STOP", "EMERGENCY"};
    for (const char* p : phases)
      if (s == p) return true;
    return false;
  }

  static std::string Suffix(const std::string& name, const char* prefix)
  {
    const size_t n = strlen(prefix);
    return name.compare(0, n, prefix) == 0 ? name.substr(n) : std::string();
  }

  void Handle(const Incoming& in)
  {
    UpdateTravel(Clock::now());
    if (in.type == "STRING" && !Suffix(in.name, "CMD_").empty())
      {
      if (IsPhase(in.text)) Command(Suffix(in.name, "CMD_"), in.text);
      else Say("ignored " + in.name + ": unknown phase '" + in.text + "'");
      }
    else if (in.type == "STRING")
      {
      Query(in);
      }
    else if (in.type == "TRANSFORM" && !Suffix(in.name, "CLB_").empty())
      {
      Calibration(Suffix(in.name, "CLB_"), in.matrix);
      }
    else if (in.type == "TRANSFORM" && !Suffix(in.name, "TGT_").empty())
      {
      Target(Suffix(in.name, "TGT_"), in.matrix);
      }
    else if (in.type == "TRANSFORM" && !Suffix(in.name, "NPOS_").empty())
      {
      if (phase == "MOVE_TO_TARGET" && inserting && !halted)
        {
        QueueTransform("ACK_" + Suffix(in.name, "NPOS_"), in.matrix, 0);
        QueueTransform("CURRENT_POSITION", position, 0);
        }
      else
        {
        Say("ignored " + in.name + ": robot in " + phase + (phase == "MOVE_TO_TARGET" ? ", not inserting" : ""));
        }
      }
    else if (in.type == "GET_STATUS")
      {
      QueueStatus("CURRENT_STATUS", 1, phase, "", 0);
      }
    else if (in.type == "GET_TRANSFORM")
      {
      QueueTransform("CURRENT_POSITION", position, 0);
      }
    else
      {
      Say("ignored " + in.type + " " + in.name);
      }
  }

  // A STRING that is not a command: a query (by device name or text, as robots differ), or unknown.
  void Query(const Incoming& in)
  {
    if (in.name == "CURRENT_POSITION" || in.text == "CURRENT_POSITION")
      {
      QueueTransform("CURRENT_POSITION", position, 0);
      QueueString("IS_IN_TARGETING_POS", InTargetingPosition() ? "1" : "0", 0);
      QueueString("HAS_REACHED_TARGET", reached ? "1" : "0", 0);
      }
    else if (in.name == "CURRENT_STATUS" || in.text == "CURRENT_STATUS")
      {
      QueueStatus(phase, 1, "", "", 0);
      }
    else if (in.name == "RETRACT_NEEDLE" || in.text == "RETRACT_NEEDLE")
      {
      if (phase == "MOVE_TO_TARGET" && inserting && !halted) QueueStatus("RETRACT_NEEDLE", 1, "", "", 0);
      else QueueStatus("RETRACT_NEEDLE", igtl::StatusMessage::STATUS_NOT_READY, "NOT_INSERTING",
                       "RETRACT_NEEDLE only in MOVE_TO_TARGET once inserting; robot in " + phase, 0);
      }
    else
      {
      Say("ignored STRING " + in.name + ": unknown");
      QueueStatus("ACK_" + in.name, 0, "", "", 0);
      }
  }

  void Command(const std::string& id, const std::string& name)
  {
    const bool halt = name == "STOP" || name == "EMERGENCY" || name == "MANUAL";
    if (halt || name == "MOVE_TO_TARGET" || name == "START_UP") CancelMotion();
    const bool wasMoving = Moving();
    phase = name;
    if (wasMoving && !Moving()) Say("travel stopped in " + phase + " after " + TravelText());
    else if (!wasMoving && Moving())
      {
      legStart = Clock::now();
      Say("travel resumed at " + TravelText());
      }
    targetingDone = false;
    inserting = false;
    QueueString("ACK_" + id, name, opt.ackDelayMs);
    QueueStatus("CURRENT_STATUS", 1, name, "", 0);
    if (name == "START_UP")
      {
      Say("start-up " + std::to_string(++startUps));
      calibrated = targetingDone = hasTarget = halted = travelling = reached = false;
      if (opt.notReady)
        QueueStatus("START_UP", igtl::StatusMessage::STATUS_NOT_READY, "DEVICE_NOT_READY",
                    "robot hardware not ready", opt.completionDelayMs);
      else
        QueueStatus("START_UP", 1, "", "", opt.completionDelayMs);
      }
    else if (name == "TARGETING")
      {
      targetingDone = calibrated;
      if (calibrated) QueueStatus("TARGETING", 1, "", "", opt.completionDelayMs);
      else QueueStatus("TARGETING", igtl::StatusMessage::STATUS_NOT_READY, "NOT_CALIBRATED",
                       "TARGETING before CALIBRATION", opt.completionDelayMs);
      }
    else if (name == "MOVE_TO_TARGET")
      {
      if (!hasTarget || halted)
        {
        QueueStatus("MOVE_TO_TARGET", igtl::StatusMessage::STATUS_NOT_READY, hasTarget ? "HALTED" : "NO_TARGET",
                    hasTarget ? "robot halted since the target was set" : "no target", 0);
        return;
        }
      if (travelling)
        {
        // stopped where it is (Moving() is false now) until TARGETING again
        QueueStatus("MOVE_TO_TARGET", igtl::StatusMessage::STATUS_NOT_READY, "NOT_IN_POSITION",
                    "travelling to the targeting position: " + TravelText(), 0);
        QueueTransform("CURRENT_POSITION", position, 0);
        return;
        }
      Move();
      }
    else if (halt)
      {
      halted = true;
      QueueStatus(name, 1, "", "", 0);
      }
  }

  // The move: CURRENT_POSITION reports from the current position to the target.
  void Move()
  {
    const int steps = opt.moveSteps > 0 ? opt.moveSteps : 1;
    const int stepMs = opt.completionDelayMs / steps;
    const Matrix from = position;
    inserting = true;
    for (int k = 1; k <= steps; ++k)
      QueueTransform("CURRENT_POSITION", Between(from, target, (double)k / steps), stepMs, true);
    Outgoing& done = Queue("STATUS", "MOVE_TO_TARGET", 0);
    done.code = 1;
    done.motion = true;
    if (opt.reachableName == "TARGET") QueueTransform("CURRENT_POSITION", target, 0, true);
  }

  void Calibration(const std::string& id, const Matrix& m)
  {
    QueueTransform("ACK_" + id, m, 0);
    if (phase != "CALIBRATION")
      QueueStatus("CALIBRATION", igtl::StatusMessage::STATUS_NOT_READY, "WRONG_PHASE",
                  "CLB outside CALIBRATION", 0);
    else if (!Rigid(m))
      {
      calibrated = false;
      QueueStatus("CALIBRATION", igtl::StatusMessage::STATUS_CONFIG_ERROR, "NOT_RIGID",
                  "calibration matrix is not rigid", 0);
      }
    else
      {
      calibrated = true;
      QueueStatus("CALIBRATION", 1, "", "", opt.completionDelayMs);
      }
  }

  void Target(const std::string& id, const Matrix& m)
  {
    QueueTransform("ACK_" + id, m, 0);
    const double reach = std::sqrt((double)m.m[0][3] * m.m[0][3] + (double)m.m[1][3] * m.m[1][3] +
                                   (double)m.m[2][3] * m.m[2][3]);
    if (phase != "TARGETING" || !targetingDone)
      QueueStatus("TARGET", igtl::StatusMessage::STATUS_NOT_READY, "WRONG_PHASE",
                  "TGT outside a completed TARGETING", 0);
    else if (!Rigid(m))
      QueueStatus("TARGET", igtl::StatusMessage::STATUS_CONFIG_ERROR, "NOT_RIGID", "target is not rigid", 0);
    else if (reach > opt.workspaceMm)
      QueueStatus("TARGET", igtl::StatusMessage::STATUS_CONFIG_ERROR, "OUT_OF_RANGE",
                  "target outside the workspace", 0);
    else
      {
      target = m;
      hasTarget = true;
      halted = reached = false;
      if (opt.travelMs > 0)
        {
        travelFrom = position;   // up to date: Handle brought the travel to now
        travelling = true;
        travelledMs = 0.0;
        legStart = targetAt = Clock::now();
        Say("travel start " + std::to_string(opt.travelMs) + " ms");
        }
      QueueStatus("TARGET", 1, "", "", opt.completionDelayMs);
      QueueTransform(opt.reachableName, target, 0);
      }
  }
};

// The library's server binds every address; a test robot listens on loopback only.
class LoopbackServerSocket : public igtl::ServerSocket
{
public:
  typedef LoopbackServerSocket Self;
  typedef igtl::SmartPointer<Self> Pointer;
  igtlNewMacro(Self);

  int CreateLoopbackServer(int port)
  {
    const int fd = socket(AF_INET, SOCK_STREAM, 0);
    if (fd < 0) return -1;
    const int on = 1;
    setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &on, sizeof on);
    sockaddr_in address;
    memset(&address, 0, sizeof address);
    address.sin_family = AF_INET;
    address.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    address.sin_port = htons((unsigned short)port);
    if (bind(fd, (sockaddr*)&address, sizeof address) != 0 || listen(fd, 1) != 0)
      {
      close(fd);
      return -1;
      }
    m_SocketDescriptor = fd;
    return 0;
  }
};

int Usage(const char* argv0)
{
  fprintf(stderr, "usage: %s <port> [--ack-delay-ms N] [--completion-delay-ms N] "
                  "[--reachable-name REACHABLE_TARGET|TARGET] [--move-steps N] [--workspace-mm R] "
                  "[--not-ready] [--travel-ms N]\n", argv0);
  return 2;
}

}  // namespace

int main(int argc, char* argv[])
{
  Options opt;
  for (int i = 1; i < argc; ++i)
    {
    const std::string a = argv[i];
    const bool hasValue = i + 1 < argc;
    if (a == "--ack-delay-ms" && hasValue) opt.ackDelayMs = atoi(argv[++i]);
    else if (a == "--completion-delay-ms" && hasValue) opt.completionDelayMs = atoi(argv[++i]);
    else if (a == "--move-steps" && hasValue) opt.moveSteps = atoi(argv[++i]);
    else if (a == "--workspace-mm" && hasValue) opt.workspaceMm = atof(argv[++i]);
    else if (a == "--reachable-name" && hasValue) opt.reachableName = argv[++i];
    else if (a == "--not-ready") opt.notReady = true;
    else if (a == "--travel-ms" && hasValue) opt.travelMs = atoi(argv[++i]);
    else if (opt.port < 0 && !a.empty() && a[0] != '-') opt.port = atoi(a.c_str());
    else return Usage(argv[0]);
    }
  if (opt.port < 0 || opt.ackDelayMs < 0 || opt.completionDelayMs < 0 || opt.travelMs < 0 ||
      (opt.reachableName != "TARGET" && opt.reachableName != "REACHABLE_TARGET"))
    return Usage(argv[0]);

  LoopbackServerSocket::Pointer server = LoopbackServerSocket::New();
  if (server->CreateLoopbackServer(opt.port) < 0) { fprintf(stderr, "cannot listen on %d\n", opt.port); return 2; }
  printf("listening %d\n", server->GetServerPort());
  fflush(stdout);

  igtl::Socket::Pointer socket;
  while (socket.IsNull()) socket = server->WaitForConnection(1000);
  Say("connected");

  Robot robot(opt, socket);
  std::thread reader(&Robot::ReadLoop, &robot);
  robot.Run();
  reader.join();
  socket->CloseSocket();
  server->CloseSocket();
  return 0;
}
