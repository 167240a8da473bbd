//! Scene editing with the mouse: a left click on the table places an obstacle, a via
//! point, the start or the goal (tool keys O / V / S / G), a left drag moves the item
//! under the cursor, Delete removes it. Every edit goes into [`SceneLayout`] and bumps its
//! revision so the planner re-plans. F5 saves the scene as JSON next to the recordings,
//! F9 loads it back. Obstacles are fixed sphere colliders the arm and the carried object
//! touch, not only pictures.
//!
//! Items live in the robot base frame (Z up) like the rest of the task scene; placing
//! puts an item at [`SceneEditor::placement_height_m`] above the clicked table point, and
//! dragging keeps an item's height.

use std::path::{Path, PathBuf};

use bevy::gizmos::config::GizmoConfigStore;
use bevy::prelude::*;

use super::palette;
use bevy_rapier3d::prelude::{Collider, RigidBody};
pub use impedance_lfd_core::recording::transport_scene;
use impedance_lfd_core::recording::{SceneObstacle, TaskScene};

use super::FrameSystems;
use super::frame::{base_from_world, world_from_base};
use super::human::{MouseDrag, grab_with_mouse, ray_plane_intersection, ray_point_distance};
use super::scene::{TABLE_SIZE, TableTop};
use super::state::{PointerRay, SceneLayout, UiCapture};

/// What a click on the table places.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash)]
pub enum SceneTool {
    #[default]
    Obstacle,
    ViaPoint,
    Start,
    Goal,
}

impl SceneTool {
    pub const ALL: [Self; 4] = [Self::Obstacle, Self::ViaPoint, Self::Start, Self::Goal];

    pub fn name(self) -> &'static str {
        match self {
            Self::Obstacle => "obstacle (O)",
            Self::ViaPoint => "via point (V)",
            Self::Start => "start (S)",
            Self::Goal => "goal (G)",
        }
    }
}

/// One editable item of the task scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SceneItem {
    Start,
    Goal,
    Obstacle(usize),
    ViaPoint(usize),
}

/// The editor's settings and state.
#[derive(Resource, Debug, Clone)]
pub struct SceneEditor {
    pub tool: SceneTool,
    /// Height above the table top of newly placed items (base z), m.
    pub placement_height_m: f64,
    /// Physical radius of newly placed obstacles, m.
    pub obstacle_radius_m: f64,
    /// Safety margin added to the physical radius of newly placed obstacles, m.
    pub safety_margin_m: f64,
    /// The item under the cursor.
    pub hovered: Option<SceneItem>,
    /// The item being dragged.
    pub dragging: Option<SceneItem>,
    /// Where F5 saves and F9 loads the scene.
    pub scene_path: PathBuf,
    /// The outcome of the last save or load, for the panel.
    pub status: String,
}

impl Default for SceneEditor {
    fn default() -> Self {
        Self {
            tool: SceneTool::Obstacle,
            placement_height_m: 0.2,
            obstacle_radius_m: 0.04,
            safety_margin_m: 0.03,
            hovered: None,
            dragging: None,
            scene_path: super::recording::default_demos_dir().join("scene.json"),
            status: String::new(),
        }
    }
}

/// The table top's footprint in the world: the centre of its top face and its half
/// extents along world X and Z.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableBounds {
    pub top_center: Vec3,
    pub half_size: Vec2,
}

impl TableBounds {
    /// Whether `p` (world) lies over the table top.
    pub fn contains_xz(&self, p: Vec3) -> bool {
        (p.x - self.top_center.x).abs() <= self.half_size.x
            && (p.z - self.top_center.z).abs() <= self.half_size.y
    }
}

/// Where a ray meets the table top (the plane `y = top_center.y` inside the bounds).
pub fn table_hit(origin: Vec3, direction: Vec3, table: &TableBounds) -> Option<Vec3> {
    ray_plane_intersection(origin, direction, table.top_center, Vec3::Y)
        .filter(|p| table.contains_xz(*p))
}

/// The world position of an item, `None` if it does not exist.
pub fn item_position(scene: &TaskScene, item: SceneItem) -> Option<Vec3> {
    let base = match item {
        SceneItem::Start => scene.start_m,
        SceneItem::Goal => scene.goal_m,
        SceneItem::Obstacle(i) => scene.obstacles.get(i)?.center_m,
        SceneItem::ViaPoint(i) => *scene.via_points_m.get(i)?,
    };
    Some(world_from_base(base))
}

/// Moves an item to `world` (base frame in the scene); false if it does not exist.
pub fn set_item_position(scene: &mut TaskScene, item: SceneItem, world: Vec3) -> bool {
    let base = base_from_world(world);
    let slot = match item {
        SceneItem::Start => &mut scene.start_m,
        SceneItem::Goal => &mut scene.goal_m,
        SceneItem::Obstacle(i) => match scene.obstacles.get_mut(i) {
            Some(o) => &mut o.center_m,
            None => return false,
        },
        SceneItem::ViaPoint(i) => match scene.via_points_m.get_mut(i) {
            Some(v) => v,
            None => return false,
        },
    };
    *slot = base;
    true
}

/// Removes an obstacle or via point; start and goal cannot be removed (false).
pub fn remove_item(scene: &mut TaskScene, item: SceneItem) -> bool {
    match item {
        SceneItem::Obstacle(i) if i < scene.obstacles.len() => {
            scene.obstacles.remove(i);
            true
        }
        SceneItem::ViaPoint(i) if i < scene.via_points_m.len() => {
            scene.via_points_m.remove(i);
            true
        }
        _ => false,
    }
}

/// The pick radius of an item, m: an obstacle's safety radius, 3 cm for points.
fn pick_radius(scene: &TaskScene, item: SceneItem) -> f32 {
    match item {
        SceneItem::Obstacle(i) => scene.obstacles[i].safety_radius_m.max(0.03) as f32,
        _ => 0.03,
    }
}

/// The item the ray passes closest to (relative to its pick radius), if it passes within
/// the pick radius of any.
pub fn pick_item(scene: &TaskScene, origin: Vec3, direction: Vec3) -> Option<SceneItem> {
    let items = [SceneItem::Start, SceneItem::Goal]
        .into_iter()
        .chain((0..scene.obstacles.len()).map(SceneItem::Obstacle))
        .chain((0..scene.via_points_m.len()).map(SceneItem::ViaPoint));
    items
        .filter_map(|item| {
            let p = item_position(scene, item)?;
            let ratio = ray_point_distance(origin, direction, p) / pick_radius(scene, item);
            (ratio <= 1.0).then_some((ratio, item))
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, item)| item)
}

/// Applies a left click at a table point (world) with `editor`'s tool; returns the item
/// placed.
pub fn place_item(scene: &mut TaskScene, editor: &SceneEditor, table_point: Vec3) -> SceneItem {
    let mut base = base_from_world(table_point);
    base[2] += editor.placement_height_m;
    match editor.tool {
        SceneTool::Obstacle => {
            scene.obstacles.push(SceneObstacle {
                center_m: base,
                radius_m: editor.obstacle_radius_m,
                safety_radius_m: editor.obstacle_radius_m + editor.safety_margin_m,
            });
            SceneItem::Obstacle(scene.obstacles.len() - 1)
        }
        SceneTool::ViaPoint => {
            scene.via_points_m.push(base);
            SceneItem::ViaPoint(scene.via_points_m.len() - 1)
        }
        SceneTool::Start => {
            scene.start_m = base;
            SceneItem::Start
        }
        SceneTool::Goal => {
            scene.goal_m = base;
            SceneItem::Goal
        }
    }
}

/// An error reading or writing a scene file, naming the file (and line and column).
#[derive(Debug, thiserror::Error)]
pub enum SceneFileError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: line {line}, column {column}: {reason}")]
    Parse {
        path: PathBuf,
        line: usize,
        column: usize,
        reason: String,
    },
    #[error("{path}: {field}: {reason}")]
    Invalid {
        path: PathBuf,
        field: String,
        reason: String,
    },
}

/// Saves a scene as pretty JSON, atomically.
pub fn save_scene(path: &Path, scene: &TaskScene) -> Result<(), SceneFileError> {
    let io = |source| SceneFileError::Io {
        path: path.to_owned(),
        source,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let text = serde_json::to_string_pretty(scene).expect("a task scene always serialises");
    impedance_lfd_core::fsutil::write_atomic(path, text.as_bytes()).map_err(io)
}

/// Loads a scene saved by [`save_scene`], checking it against the practical ranges of
/// `impedance_lfd_core::limits::check_scene` (finite points in the workspace, positive
/// radii, safety radii covering their obstacles, bounded counts).
pub fn load_scene(path: &Path) -> Result<TaskScene, SceneFileError> {
    let text = std::fs::read_to_string(path).map_err(|source| SceneFileError::Io {
        path: path.to_owned(),
        source,
    })?;
    let scene: TaskScene = serde_json::from_str(&text).map_err(|e| SceneFileError::Parse {
        path: path.to_owned(),
        line: e.line(),
        column: e.column(),
        reason: e.to_string(),
    })?;
    impedance_lfd_core::limits::check_scene("", &scene).map_err(|e| SceneFileError::Invalid {
        path: path.to_owned(),
        field: e.field,
        reason: e.reason,
    })?;
    Ok(scene)
}

pub(super) fn plugin(app: &mut App) {
    app.init_resource::<SceneEditor>()
        .add_systems(Startup, default_scene)
        .add_systems(
            Update,
            (
                edit_keys,
                hover_and_drag.after(grab_with_mouse),
                save_and_load_keys,
                publish_editing,
            )
                .chain()
                .in_set(FrameSystems::Input),
        )
        .add_systems(
            Update,
            (
                draw_scene.run_if(resource_exists::<GizmoConfigStore>),
                sync_obstacles,
            )
                .in_set(FrameSystems::Ui),
        );
}

/// Tells the scene's readers whether a drag is in progress ([`SceneLayout::editing`]).
fn publish_editing(editor: Res<SceneEditor>, mut layout: ResMut<SceneLayout>) {
    let editing = editor.dragging.is_some();
    if layout.editing != editing {
        layout.editing = editing;
    }
}

/// An empty scene becomes the transport task, so the app starts with something to do.
fn default_scene(mut layout: ResMut<SceneLayout>) {
    if layout.scene == TaskScene::default() {
        layout.scene = transport_scene();
        layout.revision += 1;
    }
}

fn table_bounds(tables: &Query<&GlobalTransform, With<TableTop>>) -> Option<TableBounds> {
    let top = tables.iter().next()?;
    let center = top.translation();
    Some(TableBounds {
        // The table top's transform is its box's centre; the top face is at y = 0.
        top_center: Vec3::new(center.x, 0.0, center.z),
        half_size: TABLE_SIZE / 2.0,
    })
}

fn edit_keys(
    keys: Res<ButtonInput<KeyCode>>,
    capture: Res<UiCapture>,
    mut editor: ResMut<SceneEditor>,
    mut layout: ResMut<SceneLayout>,
) {
    if capture.keyboard {
        return;
    }
    for (key, tool) in [
        (KeyCode::KeyO, SceneTool::Obstacle),
        (KeyCode::KeyV, SceneTool::ViaPoint),
        (KeyCode::KeyS, SceneTool::Start),
        (KeyCode::KeyG, SceneTool::Goal),
    ] {
        if keys.just_pressed(key) {
            editor.tool = tool;
        }
    }
    let delete = keys.just_pressed(KeyCode::Delete) || keys.just_pressed(KeyCode::Backspace);
    if delete
        && let Some(item) = editor.hovered.take()
        && remove_item(&mut layout.scene, item)
    {
        layout.revision += 1;
        editor.dragging = None;
    }
}

fn hover_and_drag(
    buttons: Res<ButtonInput<MouseButton>>,
    pointer: Res<PointerRay>,
    capture: Res<UiCapture>,
    mouse_drag: Res<MouseDrag>,
    tables: Query<&GlobalTransform, With<TableTop>>,
    mut editor: ResMut<SceneEditor>,
    mut layout: ResMut<SceneLayout>,
) {
    if !buttons.pressed(MouseButton::Left) {
        editor.dragging = None;
    }
    let Some(ray) = pointer.ray else {
        editor.hovered = None;
        return;
    };
    let (origin, direction) = (ray.origin, *ray.direction);
    if editor.dragging.is_none() {
        editor.hovered = pick_item(&layout.scene, origin, direction);
    }
    let Some(table) = table_bounds(&tables) else {
        return;
    };
    if let Some(item) = editor.dragging {
        // Drag in the horizontal plane at the item's height, over the table only.
        let Some(current) = item_position(&layout.scene, item) else {
            editor.dragging = None;
            return;
        };
        let plane = Vec3::new(0.0, current.y, 0.0);
        if let Some(p) = ray_plane_intersection(origin, direction, plane, Vec3::Y)
            .filter(|p| table.contains_xz(*p))
            && p.distance(current) > 1e-5
        {
            set_item_position(&mut layout.scene, item, p);
            layout.revision += 1;
        }
        return;
    }
    if !buttons.just_pressed(MouseButton::Left) || capture.pointer || mouse_drag.grab.is_some() {
        return;
    }
    if let Some(item) = editor.hovered {
        editor.dragging = Some(item);
    } else if let Some(hit) = table_hit(origin, direction, &table) {
        let item = place_item(&mut layout.scene, &editor, hit);
        layout.revision += 1;
        editor.hovered = Some(item);
        editor.dragging = Some(item);
    }
}

fn save_and_load_keys(
    keys: Res<ButtonInput<KeyCode>>,
    capture: Res<UiCapture>,
    mut editor: ResMut<SceneEditor>,
    mut layout: ResMut<SceneLayout>,
) {
    if capture.keyboard {
        return;
    }
    if keys.just_pressed(KeyCode::F5) {
        save_scene_now(&mut editor, &layout);
    }
    if keys.just_pressed(KeyCode::F9) {
        load_scene_now(&mut editor, &mut layout);
    }
}

/// Saves the scene to the editor's path, reporting the outcome in its status.
pub fn save_scene_now(editor: &mut SceneEditor, layout: &SceneLayout) {
    editor.status = match save_scene(&editor.scene_path, &layout.scene) {
        Ok(()) => format!("saved {}", editor.scene_path.display()),
        Err(e) => format!("cannot save: {e}"),
    };
}

/// Loads the scene from the editor's path (bumping the revision), reporting the outcome.
pub fn load_scene_now(editor: &mut SceneEditor, layout: &mut SceneLayout) {
    editor.status = match load_scene(&editor.scene_path) {
        Ok(scene) => {
            layout.scene = scene;
            layout.revision += 1;
            editor.hovered = None;
            editor.dragging = None;
            format!("loaded {}", editor.scene_path.display())
        }
        Err(e) => format!("cannot load: {e}"),
    };
}

fn draw_scene(mut gizmos: Gizmos, layout: Res<SceneLayout>, editor: Res<SceneEditor>) {
    let scene = &layout.scene;
    let highlight = |item: SceneItem, color: Color| {
        if editor.hovered == Some(item) || editor.dragging == Some(item) {
            palette::HOVER
        } else {
            color
        }
    };
    let marker = |gizmos: &mut Gizmos, p: Vec3, radius: f32, color: Color| {
        gizmos.sphere(p, radius, color);
        // A drop line to the table shows the height.
        gizmos.line(p, Vec3::new(p.x, 0.0, p.z), color.with_alpha(0.5));
        gizmos.circle(
            Isometry3d::new(
                Vec3::new(p.x, 0.001, p.z),
                Quat::from_rotation_x(std::f32::consts::FRAC_PI_2),
            ),
            radius,
            color.with_alpha(0.5),
        );
    };
    let start = world_from_base(scene.start_m);
    let goal = world_from_base(scene.goal_m);
    marker(
        &mut gizmos,
        start,
        0.025,
        highlight(SceneItem::Start, palette::START),
    );
    marker(
        &mut gizmos,
        goal,
        0.025,
        highlight(SceneItem::Goal, palette::GOAL),
    );
    let mut path = vec![start];
    for (i, v) in scene.via_points_m.iter().enumerate() {
        let p = world_from_base(*v);
        marker(
            &mut gizmos,
            p,
            0.018,
            highlight(SceneItem::ViaPoint(i), palette::VIA),
        );
        path.push(p);
    }
    path.push(goal);
    gizmos.linestrip(path, Color::srgba(0.3, 0.3, 0.3, 0.5));
    for (i, o) in scene.obstacles.iter().enumerate() {
        let p = world_from_base(o.center_m);
        let color = highlight(SceneItem::Obstacle(i), palette::SAFETY);
        gizmos
            .sphere(p, o.safety_radius_m as f32, color)
            .resolution(24);
        gizmos.line(p, Vec3::new(p.x, 0.0, p.z), color);
    }
}

/// An obstacle of the scene: a fixed sphere the arm and the carried object touch
/// (through the robot plugin's contact model), respawned when the scene changes.
#[derive(Component, Debug)]
pub struct ObstacleBody {
    pub index: usize,
}

/// Keeps one fixed sphere collider per obstacle of the scene (with a mesh when there are
/// render assets), respawning them when the scene's revision changes.
fn sync_obstacles(
    mut commands: Commands,
    layout: Res<SceneLayout>,
    existing: Query<Entity, With<ObstacleBody>>,
    mut meshes: Option<ResMut<Assets<Mesh>>>,
    mut materials: Option<ResMut<Assets<StandardMaterial>>>,
    mut shown_revision: Local<Option<u64>>,
    mut material: Local<Option<Handle<StandardMaterial>>>,
) {
    if *shown_revision == Some(layout.revision) {
        return;
    }
    *shown_revision = Some(layout.revision);
    for entity in &existing {
        commands.entity(entity).despawn();
    }
    let material = materials.as_deref_mut().map(|materials| {
        material
            .get_or_insert_with(|| {
                materials.add(StandardMaterial {
                    base_color: palette::OBSTACLE,
                    perceptual_roughness: 0.6,
                    ..default()
                })
            })
            .clone()
    });
    for (i, o) in layout.scene.obstacles.iter().enumerate() {
        let transform = Transform::from_translation(world_from_base(o.center_m));
        let mut entity = commands.spawn((
            Name::new(format!("obstacle {i}")),
            ObstacleBody { index: i },
            transform,
            GlobalTransform::from(transform),
            RigidBody::Fixed,
            Collider::ball(o.radius_m as f32),
        ));
        if let (Some(meshes), Some(material)) = (meshes.as_deref_mut(), material.clone()) {
            entity.insert((
                Mesh3d(meshes.add(Sphere::new(o.radius_m as f32).mesh().uv(32, 16))),
                MeshMaterial3d(material),
            ));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ray_from_above_hits_the_table_where_it_points() {
        let table = TableBounds {
            top_center: Vec3::new(0.2, 0.0, 0.0),
            half_size: Vec2::new(0.8, 0.6),
        };
        let origin = Vec3::new(1.0, 2.0, 1.0);
        let aim = Vec3::new(0.5, 0.0, -0.2);
        let hit = table_hit(origin, (aim - origin).normalize(), &table).unwrap();
        assert!(hit.distance(aim) < 1e-5, "{hit}");
        // Off the table, parallel, and pointing away all miss.
        let off = Vec3::new(1.5, 0.0, 0.0);
        assert!(table_hit(origin, (off - origin).normalize(), &table).is_none());
        assert!(table_hit(origin, Vec3::X, &table).is_none());
        assert!(table_hit(origin, Vec3::Y, &table).is_none());
    }
}
