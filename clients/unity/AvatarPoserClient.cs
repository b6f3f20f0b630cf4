// AvatarPoserClient.cs -- drives any Humanoid avatar from an AvatarPoser live server (protocol v1).
//
// Drop this file into a Unity project (2021.3 LTS or newer, .NET Standard 2.1 or .NET Framework API
// level; no packages beyond Unity's built-in XR input), add the component to any GameObject, assign the
// XR Origin, the avatar's Animator (rig type Humanoid) and optionally the head camera / controller
// Transforms, and run `avatarposer live serve`. See clients/unity/README.md and docs/clients.md.
//
// Conventions (protocol v1, hello {"convention":"unity"}):
// * Unity is left-handed: +x right, +y up, +z forward, metres; Quaternion is (x, y, z, w).
//   Unity (x, y, z) = OpenXR (x, y, -z); the project world (z-up, right-handed) is (x, z, y) of Unity.
// * What is sent: the head camera's pose (the XR view pose between the eyes) and each controller's GRIP
//   pose, all relative to the XR Origin (never the aim/pointer pose). With Unity's XR input
//   (InputDevices + CommonUsages.devicePosition / deviceRotation) the controller pose is the grip pose
//   (Unity OpenXR plugin: devicePosition/deviceRotation are the elements of /input/grip/pose;
//   pointerPosition/pointerRotation are /input/aim/pose), in tracking space, the space of the
//   Transform that holds the camera (the XR Origin's "Camera Offset").
// * What comes back: bone_rotations[j] (x, y, z, w) is the rotation of SMPL joint j relative to the SMPL
//   T-pose facing +z, in XR-Origin axes; root_position is the pelvis in XR-Origin space [m]. A bone of
//   the avatar gets  bone.rotation = origin.rotation * bone_rotations[j] * rest_j, with rest_j the bone's
//   rotation relative to the avatar's root, captured in the avatar's T-pose at Start.
//
// Everything that needs no running engine (JSON, protocol, the connection thread, the retargeting and
// IK math) is in plain classes below the MonoBehaviour's helpers, so it can be compiled and tested
// outside Unity (tests/test_clients.py compiles this file with Mono against stub UnityEngine types).

using System;
using System.Collections.Concurrent;
using System.Collections.Generic;
using System.Globalization;
using System.IO;
using System.Net.WebSockets;
using System.Text;
using System.Threading;
using System.Threading.Tasks;
using UnityEngine;
using UnityEngine.XR;

namespace AvatarPoser
{
    /// <summary>The SMPL-22 skeleton and the Unity HumanBodyBones each joint drives: the one table.</summary>
    public static class SmplHumanoid
    {
        public struct Joint
        {
            public readonly string Name;
            public readonly int Parent;
            public readonly HumanBodyBones Bone;
            public readonly bool Optional;  // Unity avatars may lack it (UpperChest, Neck, Toes, Shoulders)

            public Joint(string name, int parent, HumanBodyBones bone, bool optional)
            {
                Name = name; Parent = parent; Bone = bone; Optional = optional;
            }
        }

        // SMPL order 0-21 (avatarposer/geometry/skeleton.py JOINT_NAMES / PARENTS). Parents come before children.
        public static readonly Joint[] Joints =
        {
            new Joint("pelvis", -1, HumanBodyBones.Hips, false),
            new Joint("left_hip", 0, HumanBodyBones.LeftUpperLeg, false),
            new Joint("right_hip", 0, HumanBodyBones.RightUpperLeg, false),
            new Joint("spine1", 0, HumanBodyBones.Spine, false),
            new Joint("left_knee", 1, HumanBodyBones.LeftLowerLeg, false),
            new Joint("right_knee", 2, HumanBodyBones.RightLowerLeg, false),
            new Joint("spine2", 3, HumanBodyBones.Chest, true),
            new Joint("left_ankle", 4, HumanBodyBones.LeftFoot, false),
            new Joint("right_ankle", 5, HumanBodyBones.RightFoot, false),
            new Joint("spine3", 6, HumanBodyBones.UpperChest, true),
            new Joint("left_foot", 7, HumanBodyBones.LeftToes, true),
            new Joint("right_foot", 8, HumanBodyBones.RightToes, true),
            new Joint("neck", 9, HumanBodyBones.Neck, true),
            new Joint("left_collar", 9, HumanBodyBones.LeftShoulder, true),
            new Joint("right_collar", 9, HumanBodyBones.RightShoulder, true),
            new Joint("head", 12, HumanBodyBones.Head, false),
            new Joint("left_shoulder", 13, HumanBodyBones.LeftUpperArm, false),
            new Joint("right_shoulder", 14, HumanBodyBones.RightUpperArm, false),
            new Joint("left_elbow", 16, HumanBodyBones.LeftLowerArm, false),
            new Joint("right_elbow", 17, HumanBodyBones.RightLowerArm, false),
            new Joint("left_wrist", 18, HumanBodyBones.LeftHand, false),
            new Joint("right_wrist", 19, HumanBodyBones.RightHand, false),
        };

        public const int Count = 22;
        public const int Pelvis = 0, LeftAnkle = 7, RightAnkle = 8, Head = 15;
        public const int LeftShoulder = 16, RightShoulder = 17, LeftElbow = 18, RightElbow = 19;
        public const int LeftWrist = 20, RightWrist = 21;

        /// <summary>
        /// A rest joint of the SMPL body frame (metres; +y up, the body faces +z, +x is the body's left)
        /// in Unity axes for the same T-pose facing Unity's +z: the body's left is Unity's -x.
        /// </summary>
        public static Vector3 BodyToUnity(double x, double y, double z)
        {
            return new Vector3((float)-x, (float)y, (float)z);
        }
    }

    /// <summary>Tracker pose in XR-Origin space (Unity axes, metres); Tracked false sends it as lost.</summary>
    public struct TrackerPose
    {
        public Vector3 Position;
        public Quaternion Rotation;
        public bool Tracked;

        public TrackerPose(Vector3 position, Quaternion rotation, bool tracked)
        {
            Position = position; Rotation = rotation; Tracked = tracked;
        }
    }

    /// <summary>One "pose" reply of the server, decoded.</summary>
    public sealed class PoseMessage
    {
        public long Seq;
        public string Status;             // "ok" | "degraded" | "lost" | "reset"
        public float[] Poses;             // 66 axis-angle values, SMPL order, project world (AMASS semantics)
        public Vector3 Trans;             // AMASS trans, project world [m] (z up)
        public Quaternion[] BoneRotations; // 22, XR-Origin axes, relative to the SMPL T-pose facing +z
        public Vector3 RootPosition;      // pelvis in XR-Origin space [m]
        public bool HasBoneRotations;
    }

    /// <summary>A message the client could not use: bad JSON, a wrong field, an error reply.</summary>
    public sealed class ProtocolException : Exception
    {
        public ProtocolException(string message) : base(message) { }
    }

    /// <summary>Minimal JSON reader (objects, arrays, numbers, strings, true/false/null) for protocol v1.</summary>
    /// Unity's JsonUtility cannot read nested arrays ([[x,y,z], ...]), hence this. Objects become
    /// Dictionary&lt;string, object&gt;, arrays List&lt;object&gt;, numbers double.
    public static class MiniJson
    {
        public static object Parse(string text)
        {
            int i = 0;
            object value = ReadValue(text, ref i, 0);
            SkipSpace(text, ref i);
            if (i != text.Length) throw new ProtocolException("JSON: unexpected text after the value at " + i);
            return value;
        }

        static void SkipSpace(string s, ref int i)
        {
            while (i < s.Length && (s[i] == ' ' || s[i] == '\t' || s[i] == '\n' || s[i] == '\r')) i++;
        }

        static object ReadValue(string s, ref int i, int depth)
        {
            if (depth > 32) throw new ProtocolException("JSON: nested too deeply");
            SkipSpace(s, ref i);
            if (i >= s.Length) throw new ProtocolException("JSON: unexpected end");
            char c = s[i];
            if (c == '{')
            {
                var obj = new Dictionary<string, object>();
                i++;
                SkipSpace(s, ref i);
                if (i < s.Length && s[i] == '}') { i++; return obj; }
                while (true)
                {
                    SkipSpace(s, ref i);
                    if (i >= s.Length || s[i] != '"') throw new ProtocolException("JSON: expected a key at " + i);
                    string key = ReadString(s, ref i);
                    SkipSpace(s, ref i);
                    if (i >= s.Length || s[i] != ':') throw new ProtocolException("JSON: expected ':' at " + i);
                    i++;
                    obj[key] = ReadValue(s, ref i, depth + 1);
                    SkipSpace(s, ref i);
                    if (i < s.Length && s[i] == ',') { i++; continue; }
                    if (i < s.Length && s[i] == '}') { i++; return obj; }
                    throw new ProtocolException("JSON: expected ',' or '}' at " + i);
                }
            }
            if (c == '[')
            {
                var list = new List<object>();
                i++;
                SkipSpace(s, ref i);
                if (i < s.Length && s[i] == ']') { i++; return list; }
                while (true)
                {
                    list.Add(ReadValue(s, ref i, depth + 1));
                    SkipSpace(s, ref i);
                    if (i < s.Length && s[i] == ',') { i++; continue; }
                    if (i < s.Length && s[i] == ']') { i++; return list; }
                    throw new ProtocolException("JSON: expected ',' or ']' at " + i);
                }
            }
            if (c == '"') return ReadString(s, ref i);
            if (string.CompareOrdinal(s, i, "true", 0, 4) == 0) { i += 4; return true; }
            if (string.CompareOrdinal(s, i, "false", 0, 5) == 0) { i += 5; return false; }
            if (string.CompareOrdinal(s, i, "null", 0, 4) == 0) { i += 4; return null; }
            int start = i;
            while (i < s.Length && "+-0123456789.eE".IndexOf(s[i]) >= 0) i++;
            double number;
            if (i == start || !double.TryParse(s.Substring(start, i - start), NumberStyles.Float,
                                               CultureInfo.InvariantCulture, out number))
                throw new ProtocolException("JSON: bad value at " + start);
            return number;
        }

        static string ReadString(string s, ref int i)
        {
            var sb = new StringBuilder();
            i++;  // opening quote
            while (i < s.Length)
            {
                char c = s[i++];
                if (c == '"') return sb.ToString();
                if (c != '\\') { sb.Append(c); continue; }
                if (i >= s.Length) break;
                char e = s[i++];
                switch (e)
                {
                    case '"': sb.Append('"'); break;
                    case '\\': sb.Append('\\'); break;
                    case '/': sb.Append('/'); break;
                    case 'b': sb.Append('\b'); break;
                    case 'f': sb.Append('\f'); break;
                    case 'n': sb.Append('\n'); break;
                    case 'r': sb.Append('\r'); break;
                    case 't': sb.Append('\t'); break;
                    case 'u':
                        if (i + 4 > s.Length) throw new ProtocolException("JSON: bad \\u escape");
                        sb.Append((char)int.Parse(s.Substring(i, 4), NumberStyles.HexNumber, CultureInfo.InvariantCulture));
                        i += 4;
                        break;
                    default: throw new ProtocolException("JSON: bad escape \\" + e);
                }
            }
            throw new ProtocolException("JSON: unterminated string");
        }

        /// <summary>A JSON string literal for s (quotes and escapes).</summary>
        public static string Quote(string s)
        {
            var sb = new StringBuilder("\"");
            foreach (char c in s)
            {
                if (c == '"' || c == '\\') sb.Append('\\').Append(c);
                else if (c < ' ') sb.Append("\\u").Append(((int)c).ToString("x4", CultureInfo.InvariantCulture));
                else sb.Append(c);
            }
            return sb.Append('"').ToString();
        }

        /// <summary>A JSON number for a float, round-trip precision, invariant culture; never NaN/inf.</summary>
        public static string Number(double v)
        {
            if (double.IsNaN(v) || double.IsInfinity(v)) return "null";
            return v.ToString("R", CultureInfo.InvariantCulture);
        }

        /// <summary>A JSON number for a float, its shortest round-trip digits (0.1f is "0.1"); never NaN/inf.</summary>
        public static string Number(float v)
        {
            if (float.IsNaN(v) || float.IsInfinity(v)) return "null";
            return v.ToString("R", CultureInfo.InvariantCulture);
        }
    }

    /// <summary>Protocol v1 messages: building the client's and reading the server's.</summary>
    public static class Protocol
    {
        public const string Convention = "unity";
        public const int MaxMessageBytes = 1 << 20;

        /// <summary>hello; device is the server's device family for its default offsets ("generic", "quest",
        /// "index", "vive", "pico"), or null/empty to leave the choice to the server.</summary>
        public static string Hello(float rate, string device)
        {
            return "{\"type\":\"hello\",\"convention\":\"" + Convention + "\",\"rate\":" + MiniJson.Number(rate) +
                   (string.IsNullOrEmpty(device) ? "" : ",\"device\":" + MiniJson.Quote(device)) + "}";
        }

        public static string Control(string type)
        {
            return "{\"type\":" + MiniJson.Quote(type) + "}";
        }

        /// <summary>A frame: head, left_wrist, right_wrist device poses (XR-Origin space, Unity axes).</summary>
        public static string Frame(long seq, double time, TrackerPose head, TrackerPose leftGrip, TrackerPose rightGrip)
        {
            var sb = new StringBuilder(400);
            sb.Append("{\"type\":\"frame\",\"seq\":").Append(seq.ToString(CultureInfo.InvariantCulture));
            sb.Append(",\"time\":").Append(MiniJson.Number(time));
            AppendTracker(sb, "head", head);
            AppendTracker(sb, "left_wrist", leftGrip);
            AppendTracker(sb, "right_wrist", rightGrip);
            return sb.Append('}').ToString();
        }

        static void AppendTracker(StringBuilder sb, string name, TrackerPose t)
        {
            sb.Append(",\"").Append(name).Append("\":");
            if (!t.Tracked) { sb.Append("{\"lost\":true}"); return; }
            sb.Append("{\"position\":{\"x\":").Append(MiniJson.Number(t.Position.x))
              .Append(",\"y\":").Append(MiniJson.Number(t.Position.y))
              .Append(",\"z\":").Append(MiniJson.Number(t.Position.z))
              .Append("},\"rotation\":{\"x\":").Append(MiniJson.Number(t.Rotation.x))
              .Append(",\"y\":").Append(MiniJson.Number(t.Rotation.y))
              .Append(",\"z\":").Append(MiniJson.Number(t.Rotation.z))
              .Append(",\"w\":").Append(MiniJson.Number(t.Rotation.w)).Append("}}");
        }

        static object Field(Dictionary<string, object> obj, string key)
        {
            object v;
            if (!obj.TryGetValue(key, out v)) throw new ProtocolException("message has no \"" + key + "\"");
            return v;
        }

        static double[] Numbers(object v, int count, string what)
        {
            var list = v as List<object>;
            if (list == null || list.Count != count)
                throw new ProtocolException(what + " must be a list of " + count + " numbers");
            var result = new double[count];
            for (int k = 0; k < count; k++)
            {
                if (!(list[k] is double)) throw new ProtocolException(what + "[" + k + "] is not a number");
                result[k] = (double)list[k];
            }
            return result;
        }

        static Vector3 ToVector3(double[] v) { return new Vector3((float)v[0], (float)v[1], (float)v[2]); }

        /// <summary>The "type" of a parsed server message and its object.</summary>
        public static string TypeOf(string json, out Dictionary<string, object> obj)
        {
            obj = MiniJson.Parse(json) as Dictionary<string, object>;
            if (obj == null) throw new ProtocolException("message is not a JSON object");
            var type = Field(obj, "type") as string;
            if (type == null) throw new ProtocolException("\"type\" is not a string");
            return type;
        }

        /// <summary>ready: rest_joints (22 x 3, SMPL body frame [m]) and the server's fps.</summary>
        public static double[][] ReadReady(Dictionary<string, object> obj)
        {
            var rows = Field(obj, "rest_joints") as List<object>;
            if (rows == null || rows.Count != SmplHumanoid.Count)
                throw new ProtocolException("rest_joints must be 22 rows of [x, y, z]");
            var rest = new double[SmplHumanoid.Count][];
            for (int j = 0; j < rest.Length; j++) rest[j] = Numbers(rows[j], 3, "rest_joints[" + j + "]");
            return rest;
        }

        public static PoseMessage ReadPose(Dictionary<string, object> obj)
        {
            var pose = new PoseMessage();
            pose.Seq = (long)(double)Field(obj, "seq");
            pose.Status = Field(obj, "status") as string ?? "ok";
            var poses = Numbers(Field(obj, "poses"), 3 * SmplHumanoid.Count, "poses");
            pose.Poses = new float[poses.Length];
            for (int k = 0; k < poses.Length; k++) pose.Poses[k] = (float)poses[k];
            pose.Trans = ToVector3(Numbers(Field(obj, "trans"), 3, "trans"));
            object bones;
            if (obj.TryGetValue("bone_rotations", out bones) && bones != null)
            {
                var rows = bones as List<object>;
                if (rows == null || rows.Count != SmplHumanoid.Count)
                    throw new ProtocolException("bone_rotations must be 22 rows of [x, y, z, w]");
                pose.BoneRotations = new Quaternion[SmplHumanoid.Count];
                for (int j = 0; j < rows.Count; j++)
                {
                    var q = Numbers(rows[j], 4, "bone_rotations[" + j + "]");
                    pose.BoneRotations[j] = new Quaternion((float)q[0], (float)q[1], (float)q[2], (float)q[3]);
                }
                pose.RootPosition = ToVector3(Numbers(Field(obj, "root_position"), 3, "root_position"));
                pose.HasBoneRotations = true;
            }
            return pose;
        }
    }

    public enum ConnectionState { Idle, Connecting, Open, Reconnecting, Closed }

    /// <summary>
    /// The WebSocket connection, on a background task: connects, says hello, sends the newest frame, keeps
    /// the newest pose for the main thread, and reconnects when the connection drops. Thread-safe: the
    /// main thread calls SendFrame / SendControl / TryTakePose; nothing queues but control messages.
    /// </summary>
    public sealed class Connection : IDisposable
    {
        readonly Uri url;
        readonly CancellationTokenSource stop = new CancellationTokenSource();
        readonly SemaphoreSlim wake = new SemaphoreSlim(0);
        readonly ConcurrentQueue<string> controls = new ConcurrentQueue<string>();
        string pendingFrame;        // newest frame not yet sent (Interlocked)
        PoseMessage newestPose;     // newest pose not yet taken (Interlocked)
        double[][] restJoints;      // from "ready"
        volatile string lastError = "";
        volatile int state = (int)ConnectionState.Idle;
        volatile int connects;
        long posesReceived, errorsReceived, readyReceived;
        Task loop;

        public float Rate = 90f;               // sent in hello [Hz]
        public string Device = "";             // hello's device family; empty: the server's default
        public float ReconnectSeconds = 1f;    // wait between attempts

        public Connection(string url)
        {
            Uri parsed;
            if (!Uri.TryCreate(url, UriKind.Absolute, out parsed) || (parsed.Scheme != "ws" && parsed.Scheme != "wss"))
                throw new ArgumentException("server URL must look like ws://HOST:PORT, got \"" + url + "\"");
            this.url = parsed;
        }

        public ConnectionState State { get { return (ConnectionState)state; } }
        public string LastError { get { return lastError; } }
        /// <summary>Successful connections so far (1 after the first, +1 per reconnect).</summary>
        public int Connects { get { return connects; } }
        public long PosesReceived { get { return Interlocked.Read(ref posesReceived); } }
        public long ErrorsReceived { get { return Interlocked.Read(ref errorsReceived); } }
        /// <summary>"ready" messages so far: one per hello, and one each time the server (re)calibrates or resets.</summary>
        public long ReadyReceived { get { return Interlocked.Read(ref readyReceived); } }
        /// <summary>The calibrated avatar of the last "ready" (22 x 3, SMPL body frame [m]); null before.</summary>
        public double[][] RestJoints { get { return Volatile.Read(ref restJoints); } }

        public void Start()
        {
            if (loop != null) return;
            loop = Task.Run(new Func<Task>(RunAsync));
        }

        /// <summary>Queue a frame; a frame not yet sent is replaced (the newest wins).</summary>
        public void SendFrame(string frameJson)
        {
            Interlocked.Exchange(ref pendingFrame, frameJson);
            wake.Release();
        }

        /// <summary>Queue "calibrate" or "reset"; sent before the next frame.</summary>
        public void SendControl(string type)
        {
            controls.Enqueue(Protocol.Control(type));
            wake.Release();
        }

        /// <summary>The newest pose received since the last call, or false (older ones are dropped).</summary>
        public bool TryTakePose(out PoseMessage pose)
        {
            pose = Interlocked.Exchange(ref newestPose, null);
            return pose != null;
        }

        async Task RunAsync()
        {
            var token = stop.Token;
            while (!token.IsCancellationRequested)
            {
                state = (int)ConnectionState.Connecting;
                using (var ws = new ClientWebSocket())
                using (var session = CancellationTokenSource.CreateLinkedTokenSource(token))
                {
                    try
                    {
                        await ws.ConnectAsync(url, session.Token).ConfigureAwait(false);
                        await SendTextAsync(ws, Protocol.Hello(Rate, Device), session.Token).ConfigureAwait(false);
                        Interlocked.Exchange(ref pendingFrame, null);  // frames of an older connection
                        lastError = "";
                        connects++;
                        state = (int)ConnectionState.Open;
                        var receive = ReceiveLoopAsync(ws, session.Token);
                        var send = SendLoopAsync(ws, session.Token);
                        var first = await Task.WhenAny(receive, send).ConfigureAwait(false);
                        session.Cancel();
                        try { await Task.WhenAll(receive, send).ConfigureAwait(false); }
                        catch (Exception) { }
                        if (first.IsFaulted && first.Exception != null) throw first.Exception.GetBaseException();
                    }
                    catch (OperationCanceledException) { }
                    catch (Exception e) { lastError = e.Message; }
                }
                if (token.IsCancellationRequested) break;
                state = (int)ConnectionState.Reconnecting;
                try { await Task.Delay(TimeSpan.FromSeconds(ReconnectSeconds), token).ConfigureAwait(false); }
                catch (OperationCanceledException) { break; }
            }
            state = (int)ConnectionState.Closed;
        }

        static Task SendTextAsync(ClientWebSocket ws, string text, CancellationToken token)
        {
            var bytes = Encoding.UTF8.GetBytes(text);
            return ws.SendAsync(new ArraySegment<byte>(bytes), WebSocketMessageType.Text, true, token);
        }

        async Task SendLoopAsync(ClientWebSocket ws, CancellationToken token)
        {
            while (!token.IsCancellationRequested && ws.State == WebSocketState.Open)
            {
                await wake.WaitAsync(token).ConfigureAwait(false);
                // The frame first, then the controls: a control queued before this frame is then
                // certainly in the queue, and goes out before it.
                var frame = Interlocked.Exchange(ref pendingFrame, null);
                string control;
                while (controls.TryDequeue(out control))
                    await SendTextAsync(ws, control, token).ConfigureAwait(false);
                if (frame != null) await SendTextAsync(ws, frame, token).ConfigureAwait(false);
            }
        }

        async Task ReceiveLoopAsync(ClientWebSocket ws, CancellationToken token)
        {
            var buffer = new byte[16384];
            var message = new MemoryStream();
            while (!token.IsCancellationRequested && ws.State == WebSocketState.Open)
            {
                var result = await ws.ReceiveAsync(new ArraySegment<byte>(buffer), token).ConfigureAwait(false);
                if (result.MessageType == WebSocketMessageType.Close)
                {
                    lastError = "server closed the connection" +
                                (string.IsNullOrEmpty(result.CloseStatusDescription) ? "" : ": " + result.CloseStatusDescription);
                    try { await ws.CloseOutputAsync(WebSocketCloseStatus.NormalClosure, "", token).ConfigureAwait(false); }
                    catch (Exception) { }
                    return;
                }
                message.Write(buffer, 0, result.Count);
                if (message.Length > Protocol.MaxMessageBytes)
                    throw new ProtocolException("server message over " + Protocol.MaxMessageBytes + " bytes");
                if (!result.EndOfMessage) continue;
                var text = Encoding.UTF8.GetString(message.GetBuffer(), 0, (int)message.Length);
                message.SetLength(0);
                if (result.MessageType == WebSocketMessageType.Text) Handle(text);
            }
        }

        void Handle(string text)
        {
            try
            {
                Dictionary<string, object> obj;
                var type = Protocol.TypeOf(text, out obj);
                if (type == "pose")
                {
                    Interlocked.Exchange(ref newestPose, Protocol.ReadPose(obj));
                    Interlocked.Increment(ref posesReceived);
                }
                else if (type == "ready")
                {
                    Volatile.Write(ref restJoints, Protocol.ReadReady(obj));
                    Interlocked.Increment(ref readyReceived);
                }
                else if (type == "error")
                {
                    object m;
                    obj.TryGetValue("message", out m);
                    lastError = "server: " + (m as string ?? "(no message)");
                    Interlocked.Increment(ref errorsReceived);
                }
            }
            catch (Exception e) when (e is ProtocolException || e is InvalidCastException || e is OverflowException)
            {
                lastError = "bad server message: " + e.Message;
            }
        }

        /// <summary>Stops the loop and closes the socket (waits up to 2 s).</summary>
        public void Dispose()
        {
            if (stop.IsCancellationRequested) return;
            stop.Cancel();
            if (loop != null)
            {
                try { loop.Wait(TimeSpan.FromSeconds(2)); } catch (AggregateException) { }
            }
            state = (int)ConnectionState.Closed;
        }
    }

    /// <summary>The avatar's bones for the 22 SMPL joints and their rest rotations, and how a pose is applied.</summary>
    public sealed class HumanoidRig
    {
        public readonly Transform Root;            // the Animator's Transform
        public readonly Transform[] Bones;         // by SMPL joint; null where the avatar lacks the bone
        public readonly Quaternion[] Rest;         // bone rotation relative to Root, in the T-pose
        public readonly float LegLength;           // rest height of the hips above the lower ankle, world [m]

        HumanoidRig(Transform root, Transform[] bones, Quaternion[] rest, float legLength)
        {
            Root = root; Bones = bones; Rest = rest; LegLength = legLength;
        }

        /// <summary>Captures the rig from bone Transforms by SMPL joint; the avatar must stand in its T-pose
        /// facing its root's +z.</summary>
        public static HumanoidRig Capture(Transform root, Transform[] bones)
        {
            if (bones.Length != SmplHumanoid.Count) throw new ArgumentException("bones must have 22 entries");
            var rest = new Quaternion[SmplHumanoid.Count];
            var inverseRoot = Quaternion.Inverse(root.rotation);
            for (int j = 0; j < SmplHumanoid.Count; j++)
            {
                if (bones[j] == null && !SmplHumanoid.Joints[j].Optional)
                    throw new ArgumentException("the avatar has no " + SmplHumanoid.Joints[j].Bone + " bone");
                rest[j] = bones[j] == null ? Quaternion.identity : inverseRoot * bones[j].rotation;
            }
            Vector3 up = root.rotation * Vector3.up, hips = bones[SmplHumanoid.Pelvis].position;
            float legs = Mathf.Max(Vector3.Dot(hips - bones[SmplHumanoid.LeftAnkle].position, up),
                                   Vector3.Dot(hips - bones[SmplHumanoid.RightAnkle].position, up));
            return new HumanoidRig(root, bones, rest, legs);
        }

        /// <summary>Sets every bone's world rotation and puts the hips at rootPosition (XR-Origin space).</summary>
        public void Apply(Transform origin, Quaternion[] boneRotations, Vector3 rootPosition)
        {
            for (int j = 0; j < SmplHumanoid.Count; j++)
                if (Bones[j] != null) Bones[j].rotation = origin.rotation * boneRotations[j] * Rest[j];
            Bones[SmplHumanoid.Pelvis].position = origin.TransformPoint(rootPosition);
        }

        /// <summary>Re-sets one bone's world rotation from the pose (after IK moved its parents).</summary>
        public void ApplyRotation(Transform origin, Quaternion[] boneRotations, int joint)
        {
            if (Bones[joint] != null) Bones[joint].rotation = origin.rotation * boneRotations[joint] * Rest[joint];
        }
    }

    /// <summary>Pose math that needs no engine: SMPL forward kinematics in client axes, two-bone IK.</summary>
    public static class PoseMath
    {
        /// <summary>
        /// Joint positions of the user's SMPL skeleton in XR-Origin space [m] from a pose reply:
        /// p_j = p_parent + boneRotations[parent] * (rest offset of j in the T-pose facing +z).
        /// restJoints: the ready message's (22 x 3, SMPL body frame [m]).
        /// </summary>
        public static Vector3[] JointPositions(double[][] restJoints, Quaternion[] boneRotations, Vector3 rootPosition)
        {
            var p = new Vector3[SmplHumanoid.Count];
            p[0] = rootPosition;
            for (int j = 1; j < SmplHumanoid.Count; j++)
            {
                int parent = SmplHumanoid.Joints[j].Parent;
                var offset = SmplHumanoid.BodyToUnity(restJoints[j][0] - restJoints[parent][0],
                                                      restJoints[j][1] - restJoints[parent][1],
                                                      restJoints[j][2] - restJoints[parent][2]);
                p[j] = p[parent] + boneRotations[parent] * offset;
            }
            return p;
        }

        /// <summary>
        /// Two-bone IK: rotates upper (about its joint) and lower (about the elbow/knee) so that end reaches
        /// target (world), keeping the chain's current bend plane; bendHint (world direction) picks the plane
        /// when the chain is straight. weight in [0, 1] blends from the current pose. Bone lengths never change.
        /// Returns the remaining distance from end to target [m].
        /// </summary>
        public static float TwoBoneIk(Transform upper, Transform lower, Transform end, Vector3 target,
                                      Vector3 bendHint, float weight)
        {
            weight = Mathf.Clamp01(weight);
            if (weight <= 0f) return (end.position - target).magnitude;
            Vector3 a = upper.position, b = lower.position, c = end.position;
            target = Vector3.Lerp(c, target, weight);
            float lab = (b - a).magnitude, lbc = (c - b).magnitude;
            const float eps = 1e-5f;
            if (lab < eps || lbc < eps) return (c - target).magnitude;
            float lat = Mathf.Clamp((target - a).magnitude, Mathf.Abs(lab - lbc) + eps, lab + lbc - eps);

            // 1. open or close the middle joint so that |end - upper| = lat
            Vector3 ba = a - b, bc = c - b;
            Vector3 normal = Vector3.Cross(ba, bc);
            if (normal.magnitude < eps * lab * lbc) normal = Vector3.Cross(ba, bendHint);
            if (normal.magnitude < eps) normal = Vector3.Cross(ba, Vector3.Cross(ba, Vector3.up) + Vector3.forward * eps);
            normal = normal.normalized;
            float current = Vector3.Angle(ba, bc);
            float wanted = Mathf.Acos(Mathf.Clamp((lab * lab + lbc * lbc - lat * lat) / (2f * lab * lbc), -1f, 1f))
                           * Mathf.Rad2Deg;
            // a positive turn about normal = (ba x bc) opens the angle from ba to bc
            lower.rotation = Quaternion.AngleAxis(wanted - current, normal) * lower.rotation;

            // 2. swing the whole chain about the upper joint onto the target
            Vector3 reach = end.position - a;
            upper.rotation = Quaternion.FromToRotation(reach, target - a) * upper.rotation;
            return (end.position - target).magnitude;
        }
    }

    /// <summary>
    /// The component: streams the XR camera and controller grip poses to an AvatarPoser live server and
    /// drives a Humanoid avatar with the returned poses, hands pinned to the controllers.
    /// </summary>
    [DisallowMultipleComponent]
    public class AvatarPoserClient : MonoBehaviour
    {
        [Header("Server")]
        [Tooltip("avatarposer live serve URL; another machine (e.g. a standalone headset) needs --allow-remote")]
        public string serverUrl = "ws://127.0.0.1:8765";
        [Tooltip("Frame rate told to the server in hello [Hz]; 0 = measure from Time.unscaledDeltaTime")]
        public float rate = 0f;
        public float reconnectSeconds = 1f;
        [Tooltip("Device family for the server's default HMD/grip-to-joint offsets: generic, quest, index, vive, " +
                 "pico; empty = generic. A calibration file given to the server replaces them")]
        public string deviceFamily = "";

        [Header("Tracking (poses are sent relative to the XR Origin)")]
        [Tooltip("The XR Origin (the rig's root; the floor of the tracking space in floor mode)")]
        public Transform xrOrigin;
        [Tooltip("The XR camera (view pose between the eyes); Camera.main when empty")]
        public Transform headCamera;
        [Tooltip("Transforms that follow the controllers' GRIP pose (e.g. XRI controllers bound to devicePosition/" +
                 "deviceRotation). When empty, the grip pose is read from InputDevices (CommonUsages.devicePosition)")]
        public Transform leftController, rightController;

        [Header("Avatar")]
        [Tooltip("The avatar's Animator; its Avatar must be Humanoid")]
        public Animator avatar;
        [Tooltip("Put the avatar in the T-pose of its Avatar definition (Rig > Configure > Pose > Enforce T-Pose) before capturing the rest pose")]
        public bool useAvatarDefinitionTPose = true;
        [Tooltip("Scale the avatar so its legs are as long as the user's (from the server's calibrated skeleton)")]
        public bool scaleAvatarToUser = true;
        [Range(0f, 1f), Tooltip("Pin the avatar's hands to the user's wrists (two-bone IK after the pose)")]
        public float handPinWeight = 1f;

        [Header("Status")]
        public bool showStatus = true;

        Connection connection;
        HumanoidRig rig;
        PoseMessage pose;          // the last pose applied (kept while none newer arrives)
        double[][] scaledFor;      // the rest joints the avatar scale was computed for
        Vector3 baseScale;
        long seq;
        float measuredRate = 90f;
        string status = "idle";

        /// <summary>A one-line status: connection, last pose status and sequence number, last error.</summary>
        public string Status { get { return status; } }
        /// <summary>The server's status of the last pose applied ("ok", "degraded", "lost", "reset"), or null.</summary>
        public string PoseStatus { get { return pose == null ? null : pose.Status; } }

        void Start()
        {
            if (xrOrigin == null) xrOrigin = transform;
            if (headCamera == null && Camera.main != null) headCamera = Camera.main.transform;
            if (avatar == null) avatar = GetComponentInChildren<Animator>();
            if (avatar == null || !avatar.isHuman)
            {
                status = "no Humanoid Animator assigned";
                Debug.LogError("AvatarPoserClient: assign an Animator whose Avatar is Humanoid", this);
                enabled = false;
                return;
            }
            if (useAvatarDefinitionTPose) ApplyAvatarDefinitionTPose(avatar);
            var bones = new Transform[SmplHumanoid.Count];
            for (int j = 0; j < bones.Length; j++) bones[j] = avatar.GetBoneTransform(SmplHumanoid.Joints[j].Bone);
            try { rig = HumanoidRig.Capture(avatar.transform, bones); }
            catch (ArgumentException e)
            {
                status = e.Message;
                Debug.LogError("AvatarPoserClient: " + e.Message, this);
                enabled = false;
                return;
            }
            baseScale = avatar.transform.localScale;
            Connect();
        }

        /// <summary>(Re)connects to serverUrl; the connection retries by itself after drops.</summary>
        public void Connect()
        {
            Disconnect();
            try
            {
                connection = new Connection(serverUrl);
            }
            catch (ArgumentException e)
            {
                status = e.Message;
                Debug.LogError("AvatarPoserClient: " + e.Message, this);
                return;
            }
            connection.Rate = rate > 0f ? rate : measuredRate;
            connection.ReconnectSeconds = reconnectSeconds;
            connection.Device = deviceFamily;
            connection.Start();
        }

        public void Disconnect()
        {
            if (connection != null) connection.Dispose();
            connection = null;
        }

        /// <summary>Asks the server to calibrate the user's body from the next seconds (stand still, upright).</summary>
        public void Calibrate()
        {
            if (connection != null) connection.SendControl("calibrate");
        }

        /// <summary>Asks the server to reset the stream (after a recentre). Not named Reset: that is a Unity message.</summary>
        public void ResetStream()
        {
            if (connection != null) connection.SendControl("reset");
        }

        void LateUpdate()
        {
            if (connection == null || rig == null) return;
            if (Time.unscaledDeltaTime > 0f) measuredRate = Mathf.Lerp(measuredRate, 1f / Time.unscaledDeltaTime, 0.05f);
            if (connection.State == ConnectionState.Open)
                connection.SendFrame(Protocol.Frame(seq++, Time.realtimeSinceStartupAsDouble,
                                                    HeadPose(), GripPose(leftController, XRNode.LeftHand),
                                                    GripPose(rightController, XRNode.RightHand)));
            PoseMessage newest;
            if (connection.TryTakePose(out newest) && newest.HasBoneRotations) pose = newest;
            var rest = connection.RestJoints;
            if (scaleAvatarToUser && rest != null && !ReferenceEquals(rest, scaledFor)) ScaleAvatar(rest);
            if (pose != null) ApplyPose(pose, rest);
            status = "AvatarPoser " + connection.State.ToString().ToLowerInvariant() +
                     (pose == null ? "" : " | pose " + pose.Status + " #" + pose.Seq) +
                     (connection.Connects > 1 ? " | reconnects " + (connection.Connects - 1) : "") +
                     (string.IsNullOrEmpty(connection.LastError) ? "" : " | " + connection.LastError);
        }

        void ApplyPose(PoseMessage p, double[][] rest)
        {
            rig.Apply(xrOrigin, p.BoneRotations, p.RootPosition);
            if (rest == null || handPinWeight <= 0f) return;
            var joints = PoseMath.JointPositions(rest, p.BoneRotations, p.RootPosition);
            Vector3 back = xrOrigin.rotation * (p.BoneRotations[0] * Vector3.back);
            PinHand(SmplHumanoid.LeftShoulder, SmplHumanoid.LeftElbow, SmplHumanoid.LeftWrist, joints, back, p);
            PinHand(SmplHumanoid.RightShoulder, SmplHumanoid.RightElbow, SmplHumanoid.RightWrist, joints, back, p);
        }

        void PinHand(int shoulder, int elbow, int wrist, Vector3[] joints, Vector3 back, PoseMessage p)
        {
            var target = xrOrigin.TransformPoint(joints[wrist]);
            PoseMath.TwoBoneIk(rig.Bones[shoulder], rig.Bones[elbow], rig.Bones[wrist], target, back, handPinWeight);
            rig.ApplyRotation(xrOrigin, p.BoneRotations, wrist);  // the hand keeps the tracked orientation
        }

        void ScaleAvatar(double[][] rest)
        {
            scaledFor = rest;
            double userLegs = rest[SmplHumanoid.Pelvis][1] -
                              Math.Min(rest[SmplHumanoid.LeftAnkle][1], rest[SmplHumanoid.RightAnkle][1]);
            if (userLegs > 0.1 && rig.LegLength > 1e-3f)
                avatar.transform.localScale = baseScale * (float)(userLegs / rig.LegLength);
        }

        TrackerPose HeadPose()
        {
            if (headCamera == null) return new TrackerPose(Vector3.zero, Quaternion.identity, false);
            return new TrackerPose(xrOrigin.InverseTransformPoint(headCamera.position),
                                   Quaternion.Inverse(xrOrigin.rotation) * headCamera.rotation, true);
        }

        TrackerPose GripPose(Transform follower, XRNode node)
        {
            if (follower != null)
                return new TrackerPose(xrOrigin.InverseTransformPoint(follower.position),
                                       Quaternion.Inverse(xrOrigin.rotation) * follower.rotation,
                                       follower.gameObject.activeInHierarchy);
            // Unity XR input: devicePosition/deviceRotation are the grip pose, in tracking space, which is
            // the space of the camera's parent (the XR Origin's Camera Offset).
            var device = InputDevices.GetDeviceAtXRNode(node);
            Vector3 position;
            Quaternion rotation;
            bool tracked;
            if (!device.isValid || !device.TryGetFeatureValue(CommonUsages.devicePosition, out position) ||
                !device.TryGetFeatureValue(CommonUsages.deviceRotation, out rotation) ||
                (device.TryGetFeatureValue(CommonUsages.isTracked, out tracked) && !tracked))
                return new TrackerPose(Vector3.zero, Quaternion.identity, false);
            Transform space = headCamera != null && headCamera.parent != null ? headCamera.parent : xrOrigin;
            return new TrackerPose(xrOrigin.InverseTransformPoint(space.TransformPoint(position)),
                                   Quaternion.Inverse(xrOrigin.rotation) * (space.rotation * rotation), true);
        }

        /// <summary>Poses the avatar in the T-pose stored in its Avatar definition (HumanDescription.skeleton).</summary>
        static void ApplyAvatarDefinitionTPose(Animator animator)
        {
            if (animator.avatar == null) return;
            var skeleton = animator.avatar.humanDescription.skeleton;
            if (skeleton == null) return;
            var byName = new Dictionary<string, Transform>();
            foreach (var t in animator.GetComponentsInChildren<Transform>(true))
                if (!byName.ContainsKey(t.name)) byName[t.name] = t;
            var hips = animator.GetBoneTransform(HumanBodyBones.Hips);
            foreach (var bone in skeleton)
            {
                Transform t;
                if (!byName.TryGetValue(bone.name, out t) || t == animator.transform) continue;
                t.localRotation = bone.rotation;
                if (t == hips) t.localPosition = bone.position;
            }
        }

        void OnGUI()
        {
            if (showStatus) GUI.Label(new Rect(10, 10, 900, 24), status);
        }

        void OnDisable()
        {
            Disconnect();
            if (status.StartsWith("AvatarPoser", StringComparison.Ordinal)) status = "disconnected";
        }

        void OnEnable()
        {
            if (rig != null && connection == null) Connect();
        }
    }
}
