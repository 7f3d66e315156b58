// window.posetrack: what the dashboard shows, for the browser tests and for curious operators.
//   markers: {subjectId: {x, y, z, heading, t, seq, sigma_m, cov, novelty, novel, halo}}  the
//            latest estimate applied per subject; halo is what the last frame drew around it:
//            {seq, sigma_m, scale (px per metre), rPx (= sigma_m * scale; 0: none drawn), aPx, bPx
//            (the ellipse's semi-axes), angle}
//   stats:   {fps, latencyP50Ms, latencyP95Ms, messages, frames, ...}  live view rendering
//   plots:   {error: {series, points}, trajectory: {series, points}}  once drawn
//   history: {subjectId, source, jobId, extent, points, total, replayT, playing, x, y}  what the
//            history floor plan shows (source 'history': stored estimates; 'track': a track
//            job's result) and the replay; extent is the drawn path's diagonal in metres;
//            novel: the number of novel points, novelIntervals: [[startS, endS], ...] their runs
//            in sample time (marked on the path and the timeline); sigmaM: the replayed
//            marker's halo radius in metres
//   tracks:  {subjectId, results, shownJob}  the track results listed on the history page
//   trackDownload: {jobId, format, bytes}  the last track result downloaded
//   markers[id].posture: the posture class of the latest position (null without one)
//   drawnSubjects: [{id, x, y, z, floor (name or null), onFloor, alpha, alarm}]  the markers the
//            last live frame drew (onFloor false: faded, on another floor than the chosen one;
//            alarm: the pulsing red ring of an unacknowledged alarm)
//   alerts:  {open: [{id, kind, subject_id, acknowledged}], recent: [ids], unackedAlarms, muted,
//            sound (the AudioContext's state)}   alertBeeps: the alarm beeps played so far
//   zones:   {siteId, floor, listed, drafting (corners of the zone being drawn), naming,
//            selected, canWrite}  the live view's zone panel
//   role:    the token's role as the dashboard found it
//   history.alerts: [{id, kind, started_t, ended_t, replayT, replayEnd}]  the subject's alerts on
//            the replay timeline (replayT null: outside the loaded range)
// The canvases carry data-plan: none, loading, drawn, off-screen or error.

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
