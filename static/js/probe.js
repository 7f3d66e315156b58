// window.posetrack: what the dashboard shows, for the browser tests and for curious operators.
//   markers: {subjectId: {x, y, z, heading, t, seq}}  the latest estimate applied per subject
//   stats:   {fps, latencyP50Ms, latencyP95Ms, messages, frames, ...}  live view rendering
//   plots:   {error: {series, points}, trajectory: {series, points}}  once drawn
//   history: {subjectId, source, jobId, extent, points, total, replayT, playing, x, y}  what the
//            history floor plan shows (source 'history': stored estimates; 'track': a track
//            job's result) and the replay; extent is the drawn path's diagonal in metres
//   tracks:  {subjectId, results, shownJob}  the track results listed on the history page
//   trackDownload: {jobId, format, bytes}  the last track result downloaded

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
