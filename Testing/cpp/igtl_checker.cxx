// Reference-side checker for the interop tests, built on the OpenIGTLink C++ library.
//   igtl_checker receive <port> <count>  accept one client, decode <count> messages with the
//                                        library's CRC check, print one JSON object per message
//   igtl_checker send <host> <port>      send IMAGE (RAS and LPS), TRANSFORM, STATUS and STRING
//                                        messages with the fixed contents the tests expect
//   igtl_checker track <host> <port> <raw> <ni> <nj> <spacing i j k> <t s n (9)> <centre (3)>
//                                        send the float32 slice in <raw> as an IMAGE with that
//                                        geometry (directions, spacing, centre as the library
//                                        takes them), then print what comes back up to CHICStatus
// The JSON is written by hand so that the checker needs nothing beyond libOpenIGTLink.
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <cmath>
#include <algorithm>

#include "igtlOSUtil.h"
#include "igtlMessageHeader.h"
#include "igtlTransformMessage.h"
#include "igtlImageMessage.h"
#include "igtlStatusMessage.h"
#include "igtlStringMessage.h"
#include "igtlServerSocket.h"
#include "igtlClientSocket.h"

static std::string Escaped(const char* s)
{
  std::string out;
  for (const char* p = s; *p; ++p)
    {
    unsigned char c = (unsigned char)*p;
    if (c == '"' || c == '\\') { out += '\\'; out += (char)c; }
    else if (c < 0x20) { char buf[8]; snprintf(buf, sizeof buf, "\\u%04x", c); out += buf; }
    else { out += (char)c; }
    }
  return out;
}

static float InEndian(float v, int endian)
{
  const unsigned int probe = 1;
  const bool host_little = *(const unsigned char*)&probe == 1;
  if ((endian == igtl::ImageMessage::ENDIAN_LITTLE) != host_little)
    {
    unsigned char* b = (unsigned char*)&v;
    std::swap(b[0], b[3]);
    std::swap(b[1], b[2]);
    }
  return v;
}

static void PrintFloats(const char* key, const float* v, int n)
{
  printf(", \"%s\": [", key);
  for (int i = 0; i < n; ++i) { printf(i ? ", %.9g" : "%.9g", v[i]); }
  printf("]");
}

template <class T>
static bool ReceiveBody(igtl::Socket* socket, igtl::MessageHeader* header, typename T::Pointer& msg)
{
  msg = T::New();
  msg->SetMessageHeader(header);
  msg->AllocatePack();
  socket->Receive(msg->GetPackBodyPointer(), msg->GetPackBodySize());
  int c = msg->Unpack(1);
  return (c & igtl::MessageHeader::UNPACK_BODY) != 0;
}

// Reads one message, checks its CRC with the library and prints it as one JSON line.
// Returns false when the connection ended; `name` receives the device name.
static bool PrintOneMessage(igtl::Socket* socket, std::string& name)
{
  igtl::MessageHeader::Pointer header = igtl::MessageHeader::New();
  header->InitPack();
  int r = socket->Receive(header->GetPackPointer(), header->GetPackSize());
  if (r != header->GetPackSize()) { return false; }
  // Unpack() converts the buffer to host order in place: read the version bytes first.
  const unsigned char* raw = (const unsigned char*)header->GetPackPointer();
  const int version = (raw[0] << 8) | raw[1];
  header->Unpack();
  igtl::TimeStamp::Pointer ts = igtl::TimeStamp::New();
  header->GetTimeStamp(ts);
  const char* type = header->GetDeviceType();
  printf("{\"type\": \"%s\", \"name\": \"%s\", \"timestamp\": %.6f, \"version\": %d",
         type, Escaped(header->GetDeviceName()).c_str(), ts->GetTimeStamp(), version);

  bool crc = false;
  if (strcmp(type, "TRANSFORM") == 0)
    {
    igtl::TransformMessage::Pointer msg;
    crc = ReceiveBody<igtl::TransformMessage>(socket, header, msg);
    igtl::Matrix4x4 m;
    msg->GetMatrix(m);
    float flat[16];
    for (int i = 0; i < 4; ++i) for (int j = 0; j < 4; ++j) flat[4 * i + j] = m[i][j];
    PrintFloats("matrix", flat, 16);
    }
  else if (strcmp(type, "IMAGE") == 0)
    {
    igtl::ImageMessage::Pointer msg;
    crc = ReceiveBody<igtl::ImageMessage>(socket, header, msg);
    int size[3], svsize[3], svoff[3];
    float spacing[3], origin[3], normals[3][3];
    msg->GetDimensions(size);
    msg->GetSpacing(spacing);
    msg->GetOrigin(origin);
    msg->GetNormals(normals);
    msg->GetSubVolume(svsize, svoff);
    float sz[3] = {(float)size[0], (float)size[1], (float)size[2]};
    PrintFloats("size", sz, 3);
    PrintFloats("spacing", spacing, 3);
    PrintFloats("origin", origin, 3);
    float flat[9];
    for (int i = 0; i < 3; ++i) for (int j = 0; j < 3; ++j) flat[3 * i + j] = normals[i][j];
    PrintFloats("normals", flat, 9);
    printf(", \"scalar_type\": %d, \"coordinate\": %d, \"endian\": %d", msg->GetScalarType(),
           msg->GetCoordinateSystem(), msg->GetEndian());
    if (msg->GetScalarType() == igtl::ImageMessage::TYPE_FLOAT32 && msg->GetNumComponents() == 1)
      {
      const int n = size[0] * size[1] * size[2];
      const float* p = (const float*)msg->GetScalarPointer();
      double sum = 0.0, weighted = 0.0;
      for (int k = 0; k < n; ++k)
        {
        float v = InEndian(p[k], msg->GetEndian());
        sum += v;
        weighted += v * (k + 1);
        }
      printf(", \"pixel_sum\": %.9g, \"pixel_weighted_sum\": %.12g", sum, weighted);
      }
    }
  else if (strcmp(type, "STATUS") == 0)
    {
    igtl::StatusMessage::Pointer msg;
    crc = ReceiveBody<igtl::StatusMessage>(socket, header, msg);
    printf(", \"code\": %d, \"subcode\": %lld, \"error_name\": \"%s\", \"status\": \"%s\"",
           msg->GetCode(), (long long)msg->GetSubCode(), Escaped(msg->GetErrorName()).c_str(),
           Escaped(msg->GetStatusString()).c_str());
    }
  else if (strcmp(type, "STRING") == 0)
    {
    igtl::StringMessage::Pointer msg;
    crc = ReceiveBody<igtl::StringMessage>(socket, header, msg);
    printf(", \"encoding\": %d, \"string\": \"%s\"", msg->GetEncoding(), Escaped(msg->GetString()).c_str());
    }
  else
    {
    socket->Skip(header->GetBodySizeToRead(), 0);
    printf(", \"skipped\": true");
    crc = true;
    }
  printf(", \"crc_ok\": %s}\n", crc ? "true" : "false");
  fflush(stdout);
  name = header->GetDeviceName();
  return true;
}

static int Receive(int port, int count)
{
  igtl::ServerSocket::Pointer server = igtl::ServerSocket::New();
  if (server->CreateServer(port) < 0) { fprintf(stderr, "cannot listen on %d\n", port); return 2; }
  printf("{\"listening\": %d}\n", port);
  fflush(stdout);
  igtl::Socket::Pointer socket;
  while (socket.IsNull()) { socket = server->WaitForConnection(1000); }
  std::string name;
  for (int n = 0; n < count; ++n)
    {
    if (!PrintOneMessage(socket, name)) { fprintf(stderr, "connection ended after %d messages\n", n); return 3; }
    }
  socket->CloseSocket();
  return 0;
}

static void SetFixedTime(igtl::MessageBase* msg)
{
  igtl::TimeStamp::Pointer ts = igtl::TimeStamp::New();
  ts->SetTime(1234567890, 500000000);
  msg->SetTimeStamp(ts);
}

// The library sends pixel bytes as they are: the sender stores them in the endianness it declares.
static void SendImage(igtl::ClientSocket* socket, const char* name, int coordinate, int endian)
{
  // 5 x 3 pixel slice, i and j rotated 30 degrees about the normal, centre at (10, -20, 30) mm.
  int size[] = {5, 3, 1};
  float spacing[] = {0.5f, 0.75f, 2.0f};
  const double a = 30.0 * M_PI / 180.0;
  float t[] = {(float)cos(a), (float)sin(a), 0.0f};
  float s[] = {(float)-sin(a), (float)cos(a), 0.0f};
  float n[] = {0.0f, 0.0f, 1.0f};
  igtl::ImageMessage::Pointer msg = igtl::ImageMessage::New();
  msg->SetDimensions(size);
  msg->SetSpacing(spacing);
  msg->SetScalarType(igtl::ImageMessage::TYPE_FLOAT32);
  msg->SetEndian(endian);
  msg->SetCoordinateSystem(coordinate);
  msg->SetDeviceName(name);
  int offset[] = {0, 0, 0};
  msg->SetSubVolume(size, offset);
  msg->SetNormals(t, s, n);
  msg->SetOrigin(10.0f, -20.0f, 30.0f);
  msg->AllocateScalars();
  float* p = (float*)msg->GetScalarPointer();
  for (int j = 0; j < size[1]; ++j) for (int i = 0; i < size[0]; ++i) p[j * size[0] + i] = InEndian(100.0f * j + i, endian);
  SetFixedTime(msg);
  msg->Pack();
  socket->Send(msg->GetPackPointer(), msg->GetPackSize());
}

static int Send(const char* host, int port)
{
  igtl::ClientSocket::Pointer socket = igtl::ClientSocket::New();
  if (socket->ConnectToServer(host, port) != 0) { fprintf(stderr, "cannot connect\n"); return 2; }
  SendImage(socket, "CheckerImage", igtl::ImageMessage::COORDINATE_RAS, igtl::ImageMessage::ENDIAN_LITTLE);
  SendImage(socket, "CheckerImageLPS", igtl::ImageMessage::COORDINATE_LPS, igtl::ImageMessage::ENDIAN_BIG);

  igtl::TransformMessage::Pointer tr = igtl::TransformMessage::New();
  tr->SetDeviceName("CheckerTransform");
  igtl::Matrix4x4 m = {{0, -1, 0, 1.5f}, {1, 0, 0, -2.5f}, {0, 0, 1, 3.25f}, {0, 0, 0, 1}};
  tr->SetMatrix(m);
  SetFixedTime(tr);
  tr->Pack();
  socket->Send(tr->GetPackPointer(), tr->GetPackSize());

  igtl::StatusMessage::Pointer st = igtl::StatusMessage::New();
  st->SetDeviceName("CheckerStatus");
  st->SetCode(igtl::StatusMessage::STATUS_NOT_READY);
  st->SetSubCode(-5);
  st->SetErrorName("WARMUP");
  st->SetStatusString("robot warming up");
  SetFixedTime(st);
  st->Pack();
  socket->Send(st->GetPackPointer(), st->GetPackSize());

  igtl::StringMessage::Pointer str = igtl::StringMessage::New();
  str->SetDeviceName("CheckerString");
  str->SetEncoding(106);
  str->SetString("Gr\xc3\xbc\xc3\x9f" "e \xe2\x9c\x93");
  SetFixedTime(str);
  str->Pack();
  socket->Send(str->GetPackPointer(), str->GetPackSize());

  igtl::Sleep(200);
  socket->CloseSocket();
  return 0;
}

static int Track(char* argv[])
{
  igtl::ClientSocket::Pointer socket = igtl::ClientSocket::New();
  if (socket->ConnectToServer(argv[2], atoi(argv[3])) != 0) { fprintf(stderr, "cannot connect\n"); return 2; }
  int size[] = {atoi(argv[5]), atoi(argv[6]), 1};
  float v[15];
  for (int k = 0; k < 15; ++k) { v[k] = (float)atof(argv[7 + k]); }
  igtl::ImageMessage::Pointer msg = igtl::ImageMessage::New();
  msg->SetDimensions(size);
  msg->SetSpacing(v);
  msg->SetScalarType(igtl::ImageMessage::TYPE_FLOAT32);
  msg->SetEndian(InEndian(1.0f, igtl::ImageMessage::ENDIAN_LITTLE) == 1.0f ? igtl::ImageMessage::ENDIAN_LITTLE
                                                                             : igtl::ImageMessage::ENDIAN_BIG);
  msg->SetDeviceName("CppSlice");
  msg->SetNormals(v + 3, v + 6, v + 9);
  msg->SetOrigin(v[12], v[13], v[14]);
  msg->AllocateScalars();
  FILE* fp = fopen(argv[4], "rb");
  if (fp == NULL) { fprintf(stderr, "cannot read %s\n", argv[4]); return 2; }
  size_t got = fread(msg->GetScalarPointer(), 1, msg->GetImageSize(), fp);
  fclose(fp);
  if ((int)got != msg->GetImageSize()) { fprintf(stderr, "%s is too short\n", argv[4]); return 2; }
  igtl::TimeStamp::Pointer ts = igtl::TimeStamp::New();
  ts->GetTime();
  msg->SetTimeStamp(ts);
  msg->Pack();
  socket->Send(msg->GetPackPointer(), msg->GetPackSize());
  std::string name;
  for (int n = 0; n < 20 && name != "CHICStatus"; ++n)
    {
    if (!PrintOneMessage(socket, name)) { fprintf(stderr, "connection ended\n"); return 3; }
    }
  socket->CloseSocket();
  return 0;
}

int main(int argc, char* argv[])
{
  if (argc == 22 && strcmp(argv[1], "track") == 0) { return Track(argv); }
  if (argc == 4 && strcmp(argv[1], "receive") == 0) { return Receive(atoi(argv[2]), atoi(argv[3])); }
  if (argc == 4 && strcmp(argv[1], "send") == 0) { return Send(argv[2], atoi(argv[3])); }
  fprintf(stderr, "usage: %s receive <port> <count> | send <host> <port> | track <host> <port> <raw> "
                  "<ni> <nj> <si> <sj> <sk> <t(3)> <s(3)> <n(3)> <centre(3)>\n", argv[0]);
  return 1;
}
