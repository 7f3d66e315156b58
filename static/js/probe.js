// window.posetrack: what the dashboard shows, for the browser tests and for curious operators.
//   markers: {subjectId: {x, y, z, heading, t, seq}}  the latest estimate applied per subject
//   stats:   {fps, latencyP50Ms, latencyP95Ms, messages, frames, ...}  live view rendering
//   plots:   {error: {series, points}, trajectory: {series, points}}  once drawn
//   history: {subjectId, points, total, replayT, playing, x, y}  the loaded track and the replay

export const probe = (window.posetrack = window.posetrack || {});
probe.markers = probe.markers || {};
probe.stats = probe.stats || {
  fps: 0,
  latencyP50Ms: null,
  latencyP95Ms: null,
  messages: 0,
  frames: 0,
};
probe.plots = probe.plots || {};
