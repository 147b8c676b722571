//! Pinhole cameras: look-at extrinsics, perspective intrinsics, primary rays and
//! projection back to pixels.
//!
//! Conventions (shared by every renderer in the crate): right-handed world, Y up;
//! the camera looks along its view-space -Z with +X right and +Y up (glam's `rh`
//! camera functions); pixel `(0, 0)` is the top-left corner of the image, pixel
//! centres are at half-integers, and image rows go down.

use glam::{Mat4, Vec2, Vec3, Vec4Swizzles};
use serde::{Deserialize, Serialize};

use super::bvh::Ray;

/// A pinhole camera looking from `eye` at `target`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub eye: Vec3,
    pub target: Vec3,
    /// World up; must not be parallel to `target - eye`.
    pub up: Vec3,
    /// Vertical field of view in degrees.
    pub fov_y_deg: f32,
    pub width: u32,
    pub height: u32,
}

/// What primary-ray generation needs, precomputed once per image.
#[derive(Debug, Clone, Copy)]
pub struct RayFrame {
    origin: Vec3,
    /// Direction (unnormalised) through the top-left corner of the image.
    corner: Vec3,
    /// Direction change per pixel to the right.
    dx: Vec3,
    /// Direction change per pixel down.
    dy: Vec3,
}

impl RayFrame {
    /// The ray through image point `(x, y)` (pixel units, `(0.5, 0.5)` is the
    /// centre of the top-left pixel), unit direction.
    #[inline]
    pub fn ray(&self, x: f32, y: f32) -> Ray {
        let d = (self.corner + self.dx * x + self.dy * y).normalize();
        Ray::new(self.origin, d)
    }
}

impl Camera {
    /// A camera at `eye` looking at `target` with world up +Y.
    pub fn look_at(eye: Vec3, target: Vec3, fov_y_deg: f32, width: u32, height: u32) -> Camera {
        Camera {
            eye,
            target,
            up: Vec3::Y,
            fov_y_deg,
            width,
            height,
        }
    }

    pub fn aspect(&self) -> f32 {
        self.width as f32 / self.height.max(1) as f32
    }

    /// World to view space.
    pub fn view_matrix(&self) -> Mat4 {
        glam::camera::rh::view::look_at_mat4(self.eye, self.target, self.up.normalize())
    }

    /// View space to OpenGL clip space (NDC z in `[-1, 1]`, y up).
    pub fn projection_matrix(&self, near: f32, far: f32) -> Mat4 {
        glam::camera::rh::proj::opengl::perspective(
            self.fov_y_deg.to_radians(),
            self.aspect(),
            near,
            far,
        )
    }

    /// The unit viewing direction.
    pub fn forward(&self) -> Vec3 {
        (self.target - self.eye).normalize()
    }

    /// Precomputes primary-ray generation.
    pub fn ray_frame(&self) -> RayFrame {
        let to_world = self.view_matrix().inverse();
        let right = to_world.x_axis.xyz();
        let up = to_world.y_axis.xyz();
        let back = to_world.z_axis.xyz();
        let half_h = (self.fov_y_deg.to_radians() * 0.5).tan();
        let half_w = half_h * self.aspect();
        let (w, h) = (self.width.max(1) as f32, self.height.max(1) as f32);
        RayFrame {
            origin: self.eye,
            corner: -back - right * half_w + up * half_h,
            dx: right * (2.0 * half_w / w),
            dy: -up * (2.0 * half_h / h),
        }
    }

    /// The ray through the centre of pixel `(x, y)`.
    pub fn pixel_ray(&self, x: u32, y: u32) -> Ray {
        self.ray_frame().ray(x as f32 + 0.5, y as f32 + 0.5)
    }

    /// The image point (pixel units) where world point `p` appears, `None` if it
    /// is not in front of the camera.
    pub fn project(&self, p: Vec3) -> Option<Vec2> {
        let clip = self.projection_matrix(0.01, 100.0) * self.view_matrix() * p.extend(1.0);
        if clip.w <= 0.0 {
            return None;
        }
        let ndc = clip.xy() / clip.w;
        Some(Vec2::new(
            (ndc.x + 1.0) * 0.5 * self.width as f32,
            (1.0 - ndc.y) * 0.5 * self.height as f32,
        ))
    }

    /// The depth of `p` along the viewing direction (view-space `-z`).
    pub fn view_depth(&self, p: Vec3) -> f32 {
        (p - self.eye).dot(self.forward())
    }

    /// A world direction in view space (x right, y up, z towards the camera).
    pub fn to_view_direction(&self, d: Vec3) -> Vec3 {
        self.view_matrix().transform_vector3(d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_and_projection_agree() {
        let cam = Camera::look_at(
            Vec3::new(1.0, 2.0, 3.0),
            Vec3::new(0.1, 0.0, -0.2),
            40.0,
            64,
            48,
        );
        let frame = cam.ray_frame();
        for (x, y) in [(0.5, 0.5), (10.25, 40.0), (63.5, 47.5), (32.0, 24.0)] {
            let ray = frame.ray(x, y);
            let p = ray.origin + ray.direction * 2.7;
            let back = cam.project(p).unwrap();
            assert!(
                (back - Vec2::new(x, y)).length() < 1e-3,
                "{back} vs ({x}, {y})"
            );
        }
        // The centre ray looks at the target; the top-left corner ray is half the
        // field of view above the axis.
        let centre = frame.ray(32.0, 24.0);
        assert!((centre.direction - cam.forward()).length() < 1e-5);
        let top = frame.ray(32.0, 0.0);
        let angle = top.direction.angle_between(cam.forward()).to_degrees();
        assert!((angle - 20.0).abs() < 1e-3, "{angle}");
        assert!(top.direction.y > centre.direction.y);
        assert_eq!(cam.project(cam.eye - cam.forward()), None);
    }

    #[test]
    fn view_space_has_x_right_y_up_z_back() {
        let cam = Camera::look_at(Vec3::new(0.0, 0.0, 5.0), Vec3::ZERO, 45.0, 8, 8);
        assert!((cam.to_view_direction(Vec3::X) - Vec3::X).length() < 1e-6);
        assert!((cam.to_view_direction(Vec3::Z) - Vec3::Z).length() < 1e-6);
        assert!((cam.view_depth(Vec3::new(0.3, 0.2, 1.0)) - 4.0).abs() < 1e-6);
        // Right in the world is right in the image.
        assert!(cam.project(Vec3::new(0.5, 0.0, 0.0)).unwrap().x > 4.0);
        assert!(cam.project(Vec3::new(0.0, 0.5, 0.0)).unwrap().y < 4.0);
    }
}
