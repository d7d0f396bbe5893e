//! The command blackboard ([`topic::COMMAND`]): one [`CommandMsg`] entry in shared memory that
//! the control loop overwrites in place every cycle (no sample loan, so no allocation) and the
//! actuator side (plant or servo bridge) reads.

use iceoryx2::service::port_factory::blackboard;

use super::messages::CommandMsg;
use super::topic::{self, Board};
use super::{cleanup_dead_nodes, port_err, to_service_name, Instance, IpcError, Service};

/// Key of the command entry on the command blackboard.
pub const COMMAND_KEY: u64 = 0;

/// The command blackboard's service.
pub type CommandBoard = blackboard::PortFactory<Service, u64>;

const BOARD: Board<CommandMsg> = topic::COMMAND;

/// The control process's side of the command blackboard: it owns the board and overwrites the
/// command in place (no allocation).
pub struct CommandWriter {
    entry: iceoryx2::port::writer::EntryHandleMut<Service, u64, CommandMsg>,
    _writer: iceoryx2::port::writer::Writer<Service, u64>,
    _board: CommandBoard,
}

impl CommandWriter {
    /// Creates the instance's command blackboard with `initial` as its value.
    pub fn create(instance: &Instance, initial: CommandMsg) -> Result<Self, IpcError> {
        let name = BOARD.name(instance.instance());
        let board = instance
            .node()
            .service_builder(&to_service_name(&name)?)
            .blackboard_creator::<u64>()
            .add::<CommandMsg>(COMMAND_KEY, initial)
            .create()
            .map_err(port_err(&name, "create the blackboard"))?;
        Self::writing(board, &name)
    }

    fn writing(board: CommandBoard, name: &str) -> Result<Self, IpcError> {
        let writer = board.writer_builder().create().map_err(port_err(
            name,
            "take over the writer (is another control running?)",
        ))?;
        let entry = writer
            .entry::<CommandMsg>(&COMMAND_KEY)
            .map_err(port_err(name, "open the command entry"))?;
        Ok(Self {
            entry,
            _writer: writer,
            _board: board,
        })
    }

    /// Takes over the command blackboard if it exists (the actuator side keeps it open after a
    /// `control` died: its dead writer was cleaned up with the dead node), returning the last
    /// command written there; creates it with `initial` otherwise. Fails while another live
    /// `control` writes it.
    pub fn open_or_create(
        instance: &Instance,
        initial: CommandMsg,
    ) -> Result<(Self, Option<CommandMsg>), IpcError> {
        let name = BOARD.name(instance.instance());
        let Ok(board) = instance
            .node()
            .service_builder(&to_service_name(&name)?)
            .blackboard_opener::<u64>()
            .open()
        else {
            return Ok((Self::create(instance, initial)?, None));
        };
        let reader = board
            .reader_builder()
            .create()
            .map_err(port_err(&name, "create a reader"))?;
        let last = *reader
            .entry::<CommandMsg>(&COMMAND_KEY)
            .map_err(port_err(&name, "read the command entry"))?
            .get();
        Ok((Self::writing(board, &name)?, Some(last)))
    }

    /// Overwrites the command in place.
    pub fn write(&mut self, command: CommandMsg) {
        self.entry.update_with_copy(command);
    }
}

/// The actuator side of the command blackboard.
pub struct CommandReader {
    entry: iceoryx2::port::reader::EntryHandle<Service, u64, CommandMsg>,
    _reader: iceoryx2::port::reader::Reader<Service, u64>,
    _board: CommandBoard,
}

impl CommandReader {
    /// Opens the instance's command blackboard (fails until the control process created it).
    pub fn open(instance: &Instance) -> Result<Self, IpcError> {
        let name = BOARD.name(instance.instance());
        let board = instance
            .node()
            .service_builder(&to_service_name(&name)?)
            .blackboard_opener::<u64>()
            .open()
            .map_err(port_err(&name, "open the blackboard"))?;
        let reader = board
            .reader_builder()
            .create()
            .map_err(port_err(&name, "create the reader"))?;
        let entry = reader
            .entry::<CommandMsg>(&COMMAND_KEY)
            .map_err(port_err(&name, "open the command entry"))?;
        Ok(Self {
            entry,
            _reader: reader,
            _board: board,
        })
    }

    /// The newest command.
    pub fn read(&self) -> CommandMsg {
        *self.entry.get()
    }
}

/// The actuator side's hold on the command board: opened once control created it (retried every
/// `retry_cycles`), released when its command has gone stale so that a new control can create
/// it afresh (iceoryx2 #2008, see [`IpcError::OrphanedBoard`]); the last command read is kept,
/// so a released board's command stays stale until a fresh one comes.
pub struct CommandInput {
    retry_cycles: u64,
    board: Option<CommandReader>,
    last: Option<CommandMsg>,
}

impl CommandInput {
    pub fn new(retry_cycles: u64) -> Self {
        Self {
            retry_cycles: retry_cycles.max(1),
            board: None,
            last: None,
        }
    }

    /// The newest command at cycle `cycle` (None before control ever wrote one).
    pub fn poll(&mut self, instance: &Instance, cycle: u64) -> Option<CommandMsg> {
        if self.board.is_none() && cycle.is_multiple_of(self.retry_cycles) {
            self.board = CommandReader::open(instance).ok();
        }
        if let Some(b) = &self.board {
            self.last = Some(b.read());
        }
        self.last
    }

    /// Lets go of the board (its writer died or hangs); the resources of dead nodes are removed
    /// so that the service goes away once nobody else holds it.
    pub fn release(&mut self) {
        if self.board.take().is_some() {
            let _ = cleanup_dead_nodes();
        }
    }
}
