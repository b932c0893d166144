//! The benchmark's vocabulary of things: room types, object types and structural concepts, each
//! with a fixed random embedding (seeded) that view features are built from.

use super::rng::SplitMix64;

/// The type of a room.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum RoomType {
    /// Kitchen.
    Kitchen,
    /// Bedroom.
    Bedroom,
    /// Bathroom.
    Bathroom,
    /// Hallway.
    Hallway,
    /// Living room.
    LivingRoom,
    /// Dining room.
    DiningRoom,
    /// A staircase (viewpoints on the stairs).
    Stairs,
    /// Office.
    Office,
    /// Closet.
    Closet,
    /// Laundry room.
    Laundry,
    /// Entrance hall.
    Entrance,
    /// Gym.
    Gym,
    /// Library.
    Library,
    /// Balcony.
    Balcony,
}

impl RoomType {
    /// Every room type, in concept order.
    pub const ALL: [RoomType; 14] = [
        RoomType::Kitchen,
        RoomType::Bedroom,
        RoomType::Bathroom,
        RoomType::Hallway,
        RoomType::LivingRoom,
        RoomType::DiningRoom,
        RoomType::Stairs,
        RoomType::Office,
        RoomType::Closet,
        RoomType::Laundry,
        RoomType::Entrance,
        RoomType::Gym,
        RoomType::Library,
        RoomType::Balcony,
    ];

    /// The words used for it in instructions (the first of [`RoomType::names`]).
    pub fn name(self) -> &'static str {
        self.names()[0]
    }

    /// Every way instructions may call it.
    pub fn names(self) -> &'static [&'static str] {
        match self {
            RoomType::Kitchen => &["kitchen", "kitchen area", "cooking area"],
            RoomType::Bedroom => &["bedroom", "guest room"],
            RoomType::Bathroom => &["bathroom", "restroom"],
            RoomType::Hallway => &["hallway", "hall", "corridor", "passage"],
            RoomType::LivingRoom => &[
                "living room",
                "lounge",
                "family room",
                "sitting room",
                "den",
            ],
            RoomType::DiningRoom => &[
                "dining room",
                "dining area",
                "eating area",
                "breakfast room",
            ],
            RoomType::Stairs => &["staircase", "stairway", "stairwell"],
            RoomType::Office => &["office", "study", "home office"],
            RoomType::Closet => &["closet", "storage room", "storage area"],
            RoomType::Laundry => &["laundry room", "utility room", "laundry", "wash room"],
            RoomType::Entrance => &["entrance hall", "foyer", "lobby", "entry hall"],
            RoomType::Gym => &[
                "gym",
                "exercise room",
                "workout room",
                "fitness room",
                "weight room",
            ],
            RoomType::Library => &["library", "reading room"],
            RoomType::Balcony => &["balcony", "terrace", "deck"],
        }
    }

    /// Objects typically found in this room, with relative frequencies.
    pub fn furniture(self) -> &'static [(ObjectType, f64)] {
        use ObjectType::*;
        match self {
            RoomType::Kitchen => &[
                (Fridge, 3.0),
                (Oven, 2.0),
                (Sink, 2.0),
                (Counter, 2.0),
                (Table, 1.0),
                (Stool, 1.0),
                (Microwave, 1.0),
            ],
            RoomType::Bedroom => &[
                (Bed, 4.0),
                (Dresser, 2.0),
                (Wardrobe, 1.5),
                (Lamp, 1.5),
                (Mirror, 1.0),
                (Armchair, 0.5),
                (Window, 1.0),
            ],
            RoomType::Bathroom => &[
                (Toilet, 3.0),
                (Sink, 3.0),
                (Tub, 2.0),
                (Shower, 2.0),
                (Mirror, 2.0),
                (Towels, 1.0),
            ],
            RoomType::Hallway => &[
                (Painting, 3.0),
                (Plant, 2.0),
                (Bench, 1.0),
                (Clock, 1.0),
                (Cabinet, 1.0),
            ],
            RoomType::LivingRoom => &[
                (Sofa, 4.0),
                (Tv, 2.5),
                (Armchair, 2.0),
                (Fireplace, 1.5),
                (Piano, 0.7),
                (Plant, 1.0),
                (Lamp, 1.0),
                (Window, 1.0),
            ],
            RoomType::DiningRoom => &[
                (Table, 4.0),
                (Chairs, 3.0),
                (Cabinet, 1.0),
                (Vase, 1.0),
                (Painting, 1.0),
            ],
            RoomType::Stairs => &[(Railing, 3.0), (Painting, 1.0)],
            RoomType::Office => &[
                (Desk, 4.0),
                (Computer, 2.0),
                (Shelves, 2.0),
                (Chair, 2.0),
                (Lamp, 1.0),
            ],
            RoomType::Closet => &[(Shelves, 3.0), (Coats, 2.0), (Boxes, 1.0)],
            RoomType::Laundry => &[(WashingMachine, 4.0), (Sink, 1.0), (Shelves, 1.0)],
            RoomType::Entrance => &[
                (Bench, 2.0),
                (Mirror, 1.0),
                (Plant, 2.0),
                (Statue, 1.0),
                (Coats, 1.0),
            ],
            RoomType::Gym => &[
                (Weights, 3.0),
                (Bike, 2.0),
                (Mirror, 1.5),
                (Tv, 1.0),
                (Bench, 1.0),
            ],
            RoomType::Library => &[
                (Books, 4.0),
                (Shelves, 2.0),
                (Armchair, 1.5),
                (Desk, 1.0),
                (Globe, 1.0),
                (Lamp, 1.0),
            ],
            RoomType::Balcony => &[(Railing, 2.0), (Chairs, 2.0), (Plant, 2.0), (Table, 1.0)],
        }
    }
}

/// The type of an object placed in a room.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[allow(missing_docs)]
pub enum ObjectType {
    Sofa,
    Bed,
    Sink,
    Table,
    Plant,
    Painting,
    Chair,
    Chairs,
    Tv,
    Fridge,
    Tub,
    Toilet,
    Shower,
    Mirror,
    Lamp,
    Dresser,
    Wardrobe,
    Oven,
    Counter,
    Fireplace,
    Armchair,
    Desk,
    Computer,
    Shelves,
    WashingMachine,
    Railing,
    Cabinet,
    Piano,
    Vase,
    Window,
    Bench,
    Clock,
    Statue,
    Stool,
    Microwave,
    Towels,
    Coats,
    Boxes,
    Books,
    Weights,
    Bike,
    Globe,
    Curtains,
    Rug,
}

impl ObjectType {
    /// Every object type, in concept order.
    pub const ALL: [ObjectType; 44] = {
        use ObjectType::*;
        [
            Sofa,
            Bed,
            Sink,
            Table,
            Plant,
            Painting,
            Chair,
            Chairs,
            Tv,
            Fridge,
            Tub,
            Toilet,
            Shower,
            Mirror,
            Lamp,
            Dresser,
            Wardrobe,
            Oven,
            Counter,
            Fireplace,
            Armchair,
            Desk,
            Computer,
            Shelves,
            WashingMachine,
            Railing,
            Cabinet,
            Piano,
            Vase,
            Window,
            Bench,
            Clock,
            Statue,
            Stool,
            Microwave,
            Towels,
            Coats,
            Boxes,
            Books,
            Weights,
            Bike,
            Globe,
            Curtains,
            Rug,
        ]
    };

    /// The words used for it in instructions (with "the"; the first of [`ObjectType::names`]).
    pub fn name(self) -> &'static str {
        self.names()[0]
    }

    /// Every way instructions may call it.
    pub fn names(self) -> &'static [&'static str] {
        use ObjectType::*;
        match self {
            Sofa => &["sofa", "couch"],
            Bed => &["bed"],
            Sink => &["sink", "basin"],
            Table => &["table"],
            Plant => &["plant", "house plant", "plant pot"],
            Painting => &["painting", "picture", "artwork", "framed picture"],
            Chair => &["chair", "seat"],
            Chairs => &["chairs", "seats", "set of chairs", "group of chairs"],
            Tv => &["tv", "television"],
            Fridge => &["fridge", "refrigerator"],
            Tub => &["tub", "bath tub"],
            Toilet => &["toilet"],
            Shower => &["shower", "shower stall"],
            Mirror => &["mirror"],
            Lamp => &["lamp", "floor lamp", "standing lamp"],
            Dresser => &["dresser", "chest of drawers"],
            Wardrobe => &["wardrobe"],
            Oven => &["oven", "stove"],
            Counter => &["counter", "kitchen counter"],
            Fireplace => &["fireplace", "hearth"],
            Armchair => &["armchair", "easy chair", "arm chair"],
            Desk => &["desk", "writing desk"],
            Computer => &["computer", "computer screen", "monitor"],
            Shelves => &["shelves", "shelf"],
            WashingMachine => &["washing machine"],
            Railing => &["railing", "rail"],
            Cabinet => &["cabinet", "cupboard"],
            Piano => &["piano"],
            Vase => &["vase", "flower vase"],
            Window => &["window"],
            Bench => &["bench"],
            Clock => &["clock", "wall clock"],
            Statue => &["statue", "sculpture"],
            Stool => &["stool", "bar stool"],
            Microwave => &["microwave", "microwave oven"],
            Towels => &["towels", "towel rack", "hanging towels"],
            Coats => &["coats", "coat rack"],
            Boxes => &["boxes", "stack of boxes", "pile of boxes"],
            Books => &["books", "stack of books"],
            Weights => &["weights", "weight rack"],
            Bike => &["bike", "exercise bike", "bicycle"],
            Globe => &["globe", "world globe"],
            Curtains => &["curtains"],
            Rug => &["rug", "carpet"],
        }
    }

    /// Height of the object's visual centre above the floor, metres.
    pub fn height(self) -> f64 {
        use ObjectType::*;
        match self {
            Painting | Mirror | Clock | Window | Cabinet | Shelves | Coats | Curtains => 1.6,
            Tv | Wardrobe | Fridge | Shower | Lamp | Statue | Microwave | Towels => 1.2,
            Bed | Sofa | Table | Toilet | Tub | Bench | Stool | Boxes | Chairs | Chair
            | Weights => 0.5,
            Rug => 0.05,
            _ => 0.9,
        }
    }

    /// How strongly the object shows in a view (its apparent size at 1 m).
    pub fn salience(self) -> f64 {
        use ObjectType::*;
        match self {
            Bed | Sofa | Fridge | Wardrobe | Piano | Fireplace | Tub | Shower | Table => 1.4,
            Clock | Vase | Towels | Computer | Microwave | Boxes | Stool | Globe => 0.8,
            _ => 1.0,
        }
    }

    /// Whether an instruction may use it as a place to stop or turn at.
    pub fn is_landmark(self) -> bool {
        !matches!(
            self,
            ObjectType::Railing | ObjectType::Window | ObjectType::Curtains
        )
    }
}

/// A visible attribute of an object (colour, material, size).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[allow(missing_docs)]
pub enum Attribute {
    White,
    Black,
    Wooden,
    Large,
    Small,
    Round,
    Glass,
    Red,
    Blue,
    Brown,
    Grey,
    Leather,
    Green,
    Yellow,
    Metal,
    Golden,
}

impl Attribute {
    /// Every attribute, in concept order.
    pub const ALL: [Attribute; 16] = {
        use Attribute::*;
        [
            White, Black, Wooden, Large, Small, Round, Glass, Red, Blue, Brown, Grey, Leather,
            Green, Yellow, Metal, Golden,
        ]
    };

    /// The word for it (the first of [`Attribute::names`]).
    pub fn name(self) -> &'static str {
        self.names()[0]
    }

    /// Every word instructions may use for it.
    pub fn names(self) -> &'static [&'static str] {
        use Attribute::*;
        match self {
            White => &["white"],
            Black => &["black"],
            Wooden => &["wooden", "wood"],
            Large => &["large", "big"],
            Small => &["small", "little"],
            Round => &["round"],
            Glass => &["glass"],
            Red => &["red"],
            Blue => &["blue"],
            Brown => &["brown"],
            Grey => &["grey", "gray"],
            Leather => &["leather"],
            Green => &["green"],
            Yellow => &["yellow"],
            Metal => &["metal", "metallic"],
            Golden => &["golden", "gold"],
        }
    }
}

/// Everything that has an embedding: the room types, the object types and the structure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Concept {
    /// The look of a room of this type (walls, floor, light).
    Room(RoomType),
    /// An object.
    Object(ObjectType),
    /// An object's attribute.
    Attribute(Attribute),
    /// A doorway between two rooms.
    Door,
    /// Steps going up or down.
    Steps,
    /// Open, walkable floor (a navigable direction).
    OpenFloor,
    /// A wall or other obstacle close by.
    Wall,
    /// The ceiling (upper views).
    Ceiling,
    /// The floor right under the camera (lower views).
    Ground,
}

/// Number of structural concepts after the rooms and objects.
const STRUCTURAL: usize = 6;

impl Concept {
    /// Total number of concepts.
    pub const COUNT: usize =
        RoomType::ALL.len() + ObjectType::ALL.len() + Attribute::ALL.len() + STRUCTURAL;

    /// Dense index in `0..COUNT`.
    pub fn index(self) -> usize {
        let rooms = RoomType::ALL.len();
        let objects = ObjectType::ALL.len() + Attribute::ALL.len();
        match self {
            Concept::Room(r) => r as usize,
            Concept::Object(o) => rooms + o as usize,
            Concept::Attribute(a) => rooms + ObjectType::ALL.len() + a as usize,
            Concept::Door => rooms + objects,
            Concept::Steps => rooms + objects + 1,
            Concept::OpenFloor => rooms + objects + 2,
            Concept::Wall => rooms + objects + 3,
            Concept::Ceiling => rooms + objects + 4,
            Concept::Ground => rooms + objects + 5,
        }
    }
}

/// Fixed random embeddings, one `dim`-vector per concept, entries standard normal.
#[derive(Debug, Clone)]
pub struct ConceptEmbeddings {
    dim: usize,
    data: Vec<f32>,
}

impl ConceptEmbeddings {
    /// The embeddings for `seed` (the same seed always gives the same vectors).
    pub fn new(seed: u64, dim: usize) -> Self {
        let mut rng = SplitMix64::for_tag(seed, "concept-embeddings");
        let data = (0..Concept::COUNT * dim)
            .map(|_| rng.normal() as f32)
            .collect();
        Self { dim, data }
    }

    /// Embedding width.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The embedding of concept number `index`.
    pub fn get(&self, index: usize) -> &[f32] {
        &self.data[index * self.dim..(index + 1) * self.dim]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn concept_indices_are_dense_and_distinct() {
        let mut all: Vec<usize> = RoomType::ALL
            .iter()
            .map(|r| Concept::Room(*r).index())
            .chain(ObjectType::ALL.iter().map(|o| Concept::Object(*o).index()))
            .chain(
                Attribute::ALL
                    .iter()
                    .map(|a| Concept::Attribute(*a).index()),
            )
            .chain(
                [
                    Concept::Door,
                    Concept::Steps,
                    Concept::OpenFloor,
                    Concept::Wall,
                    Concept::Ceiling,
                    Concept::Ground,
                ]
                .iter()
                .map(|c| c.index()),
            )
            .collect();
        all.sort_unstable();
        assert_eq!(all, (0..Concept::COUNT).collect::<Vec<_>>());
        for (i, o) in ObjectType::ALL.iter().enumerate() {
            assert_eq!(*o as usize, i, "{o:?} out of order in ALL");
        }
        for (i, r) in RoomType::ALL.iter().enumerate() {
            assert_eq!(*r as usize, i, "{r:?} out of order in ALL");
        }
    }

    #[test]
    fn embeddings_are_seeded_and_nearly_orthogonal() {
        let a = ConceptEmbeddings::new(1, 512);
        let b = ConceptEmbeddings::new(1, 512);
        let c = ConceptEmbeddings::new(2, 512);
        assert_eq!(a.get(3), b.get(3));
        assert_ne!(a.get(3), c.get(3));
        let dot = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(p, q)| p * q).sum::<f32>();
        let cos =
            dot(a.get(0), a.get(1)) / (dot(a.get(0), a.get(0)) * dot(a.get(1), a.get(1))).sqrt();
        assert!(cos.abs() < 0.2, "cos {cos}");
    }
}
