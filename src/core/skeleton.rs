//! Skeletons and motions from motion capture, and forward kinematics.
//!
//! A [`Motion`] is what the mocap importers (BVH, ASF/AMC) produce: a joint hierarchy with rest
//! offsets, and per frame the root position and every joint's local rotation, all in the source's
//! own axes (Y up, subject facing `+Z`) but already in metres. [`Motion::forward_kinematics`] turns a
//! frame into global joint positions and rotations in the posetrack world frame (Z up, facing `+x`,
//! see [`super::math`]).
//!
//! Rotations follow the BVH convention: a joint's global rotation is the rotation from the skeleton's
//! all-zero pose (every joint frame aligned with the source axes) to the current pose. That is what
//! a body-worn device aligned with the world in that pose reads. The ASF/AMC importer converts CMU's
//! bone axes into the same convention, as CMU's own BVH conversion did, so the BVH and ASF/AMC
//! copies of one capture agree; skeletons with different zero poses (the SNU retargeted one) read
//! different globals for the same physical pose, which is why one model serves one skeleton.

use super::math::{y_up_rotation_to_world, y_up_to_world};
use nalgebra::{UnitQuaternion, Vector3};

/// One joint of a skeleton.
#[derive(Clone, Debug, PartialEq)]
pub struct Joint {
    /// Name as in the source file (`"lfemur"`, `"pelvis"`, `"root"`...).
    pub name: String,
    /// Index of the parent joint; `None` for the root. Parents always come before their children.
    pub parent: Option<usize>,
    /// Position of this joint relative to its parent in the parent's rest frame, metres, source axes.
    pub offset: Vector3<f64>,
    /// End-site offset for a leaf joint, metres, source axes.
    pub end_site: Option<Vector3<f64>>,
}

/// A joint hierarchy. Joint 0 is the root.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Skeleton {
    pub joints: Vec<Joint>,
}

impl Skeleton {
    /// Index of the joint called `name`.
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// Rest-pose global positions of every joint, metres, source axes, root at the origin.
    pub fn rest_positions(&self) -> Vec<Vector3<f64>> {
        let mut out: Vec<Vector3<f64>> = Vec::with_capacity(self.joints.len());
        for j in &self.joints {
            let p = match j.parent {
                Some(p) => out[p] + j.offset,
                None => Vector3::zeros(),
            };
            out.push(p);
        }
        out
    }
}

/// A captured motion: skeleton plus frames. Produced by the importers in `crate::formats`.
#[derive(Clone, Debug, PartialEq)]
pub struct Motion {
    /// The hierarchy.
    pub skeleton: Skeleton,
    /// Seconds between frames.
    pub frame_time: f64,
    /// Root position per frame, metres, source axes.
    pub root_positions: Vec<Vector3<f64>>,
    /// Local rotation of every joint per frame (`rotations[frame][joint]`), rest-relative: identity
    /// is the rest pose. Global rest-relative rotation of a joint is the product of the local ones
    /// from the root down.
    pub rotations: Vec<Vec<UnitQuaternion<f64>>>,
}

/// Global state of every joint of one frame, in the world frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Pose {
    /// Joint positions, metres, world frame.
    pub positions: Vec<Vector3<f64>>,
    /// Joint global rest-relative rotations, world frame.
    pub rotations: Vec<UnitQuaternion<f64>>,
}

impl Motion {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.root_positions.len()
    }

    /// True when there are no frames.
    pub fn is_empty(&self) -> bool {
        self.root_positions.is_empty()
    }

    /// Forward kinematics of frame `f` into the world frame (Z up). Panics if `f` is out of range.
    pub fn forward_kinematics(&self, f: usize) -> Pose {
        let joints = &self.skeleton.joints;
        let local = &self.rotations[f];
        let mut pos: Vec<Vector3<f64>> = Vec::with_capacity(joints.len());
        let mut rot: Vec<UnitQuaternion<f64>> = Vec::with_capacity(joints.len());
        for (i, j) in joints.iter().enumerate() {
            match j.parent {
                None => {
                    pos.push(self.root_positions[f]);
                    rot.push(local[i]);
                }
                Some(p) => {
                    // The joint sits at the parent's rest offset carried by the parent's rotation;
                    // its own rotation composes onto the parent's.
                    pos.push(pos[p] + rot[p] * j.offset);
                    rot.push(rot[p] * local[i]);
                }
            }
        }
        Pose {
            positions: pos.iter().map(y_up_to_world).collect(),
            rotations: rot.iter().map(y_up_rotation_to_world).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::math::Axis;

    fn leg() -> Motion {
        let skeleton = Skeleton {
            joints: vec![
                Joint {
                    name: "pelvis".into(),
                    parent: None,
                    offset: Vector3::zeros(),
                    end_site: None,
                },
                Joint {
                    name: "femur".into(),
                    parent: Some(0),
                    offset: Vector3::new(0.1, 0.0, 0.0),
                    end_site: None,
                },
                Joint {
                    name: "tibia".into(),
                    parent: Some(1),
                    offset: Vector3::new(0.0, -0.4, 0.0),
                    end_site: Some(Vector3::new(0.0, -0.4, 0.0)),
                },
            ],
        };
        Motion {
            skeleton,
            frame_time: 0.1,
            root_positions: vec![Vector3::new(0.0, 1.0, 0.0)],
            // Hip flexed 90 degrees about the source x axis: the thigh swings forward (+Z source).
            rotations: vec![vec![
                UnitQuaternion::identity(),
                Axis::X.rotation(-std::f64::consts::FRAC_PI_2),
                UnitQuaternion::identity(),
            ]],
        }
    }

    /// Hand derivation in source axes: the hip is at root + (0.1, 0, 0) = (0.1, 1, 0); the thigh
    /// vector (0, -0.4, 0) rotated by R_x(-90 deg) is (0, 0, 0.4), so the knee is forward of the hip.
    #[test]
    fn forward_kinematics_of_a_flexed_hip() {
        let m = leg();
        let pose = m.forward_kinematics(0);
        // World = (z, x, y) of source: hip (0, 0.1, 1), knee (0.4, 0.1, 1).
        let hip = pose.positions[1];
        let knee = pose.positions[2];
        assert!((hip - Vector3::new(0.0, 0.1, 1.0)).norm() < 1e-12);
        assert!(
            (knee - Vector3::new(0.4, 0.1, 1.0)).norm() < 1e-12,
            "{knee}"
        );
        // Source x is world y, so the thigh rotation is R_y(-90 deg) in world axes, which indeed
        // carries down (0, 0, -1) to forward (1, 0, 0); the shin inherits it.
        let expect = Axis::Y.rotation(-std::f64::consts::FRAC_PI_2);
        assert!(pose.rotations[1].angle_to(&expect) < 1e-12);
        assert!(pose.rotations[2].angle_to(&expect) < 1e-12);
    }
}
